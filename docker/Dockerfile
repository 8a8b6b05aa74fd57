# DECI service image: the `deci` command with the API, the live worker and the report job.
# Build from the project root:  docker build -f docker/Dockerfile -t deci .
# BASE_IMAGE: any Debian-like image with Python 3.11+ and its venv module (docker/README.md builds
# one from Debian's own packages where no image registry is reachable).
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg \
    MPLCONFIGDIR=/tmp/matplotlib \
    NUMBA_CACHE_DIR=/tmp/numba \
    DECI_CONFIG=/srv/deci/config/default.toml \
    PATH=/opt/deci/bin:$PATH

WORKDIR /srv/deci

# The project from the repository (its dependencies from pyproject.toml, psycopg for PostgreSQL
# included) in its own virtual environment, /opt/deci (first on PATH): the same on python:3.11-slim
# and on Debian's python3, whose system site is not pip's to change (PEP 668).
COPY pyproject.toml README.md ./
COPY ingest ./ingest
COPY service ./service
RUN python3 -m venv /opt/deci \
    && pip install . && rm -rf build *.egg-info

# Settings and area files; the store's folder (SQLite file or Parquet dataset, store.data_dir = "var")
# and the reports are volumes. docker/compose.yaml puts the SQL tables in PostgreSQL.
COPY config ./config
RUN useradd --system --uid 10001 --home-dir /srv/deci deci \
    && mkdir -p /srv/deci/var /srv/deci/reports \
    && chown -R deci:deci /srv/deci/var /srv/deci/reports
USER deci
VOLUME ["/srv/deci/var", "/srv/deci/reports"]

EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"

# In a container the API must listen on every interface; set API keys (DECI_API__API_KEYS) for that.
CMD ["deci", "serve", "--host", "0.0.0.0", "--port", "8000"]
