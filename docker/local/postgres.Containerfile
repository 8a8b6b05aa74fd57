# PostgreSQL from Debian's own package, for hosts that cannot pull postgres:16 (no image registry).
# It keeps the official image's interface that docker/compose.yaml uses: POSTGRES_DB,
# POSTGRES_USER, POSTGRES_PASSWORD, the data in /var/lib/postgresql/data, pg_isready on PATH.
ARG BASE_IMAGE=localhost/deci-base:bookworm
FROM ${BASE_IMAGE}
# no cluster at install time: the entrypoint makes one in the data volume on first start
RUN mkdir -p /etc/postgresql-common \
    && echo "create_main_cluster = false" > /etc/postgresql-common/createcluster.conf \
    && apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends postgresql \
    && rm -rf /var/lib/apt/lists/*
COPY postgres-entrypoint.sh /usr/local/bin/postgres-entrypoint
ENV PGDATA=/var/lib/postgresql/data
VOLUME ["/var/lib/postgresql/data"]
EXPOSE 5432
STOPSIGNAL SIGINT
CMD ["/usr/local/bin/postgres-entrypoint"]
