# DECI on one host: PostgreSQL holds the store, the live worker writes it, two API replicas
# serve it behind one port (an nginx proxy), and the report job writes last month's report on
# the 1st of each month.
#
#   docker compose -f docker/compose.yaml up -d           # http://127.0.0.1:8000/?access_token=<token>
#   docker compose -f docker/compose.yaml up -d --scale api=3
#
# The store is PostgreSQL, not SQLite: several API processes and the worker use it at once,
# from several containers (a SQLite file in a shared volume is for one host process at a time;
# for that, run the image alone, see docker/README.md).
#
# Variables (a .env file beside this one, or the environment):
#   DECI_API_KEYS      SHA-256 digests of the read-only API tokens, comma-separated (required in
#                      practice: behind the proxy no client is on loopback, so without keys the
#                      API answers only /healthz and the dashboard's static files)
#   DECI_INGEST_ARGS   what `deci ingest` reads (default: the built-in simulator)
#   DECI_REPORT_AREAS  areas to report each month (default: messina)
#   POSTGRES_PASSWORD  password of the `deci` database user (default: deci)
#   DECI_PORT          host port of the API on 127.0.0.1 (default: 8000)
#   DECI_IMAGE, DECI_BASE_IMAGE, DECI_POSTGRES_IMAGE, DECI_NGINX_IMAGE
#                      the images (defaults: deci:latest built on python:3.11-slim, postgres:16,
#                      nginx:1.27-alpine); docker/README.md builds local ones from Debian packages
# Any other setting: DECI_<SECTION>__<KEY> lines in docker/deci.env (optional file), read by
# every DECI service.

name: deci

x-deci: &deci
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      BASE_IMAGE: ${DECI_BASE_IMAGE:-python:3.11-slim}
  image: ${DECI_IMAGE:-deci:latest}
  restart: unless-stopped
  env_file:
    - path: deci.env
      required: false
  volumes:
    - deci-var:/srv/deci/var          # Parquet dataset and the worker's status files
    - deci-reports:/srv/deci/reports  # monthly reports
  environment: &deci-env
    DECI_CONFIG: /srv/deci/config/default.toml
    DECI_STORE__DATABASE_URL: postgresql+psycopg://deci:${POSTGRES_PASSWORD:-deci}@postgres:5432/deci
  depends_on:
    postgres:
      condition: service_healthy

services:
  postgres:
    image: ${DECI_POSTGRES_IMAGE:-postgres:16}
    restart: unless-stopped
    environment:
      POSTGRES_DB: deci
      POSTGRES_USER: deci
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-deci}
    volumes:
      - deci-pg:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U deci -d deci"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 20s

  worker:
    <<: *deci
    command: ["sh", "-c", "exec deci ingest ${DECI_INGEST_ARGS:---source sim}"]
    healthcheck:
      disable: true
    x-healthcheck-disabled: >-
      the worker has no port to probe; a stalled feed shows as "stale" on the API's /readyz
      (api.live_fresh_s), and restart: unless-stopped restarts the worker when it exits

  api:
    <<: *deci
    command: ["deci", "serve", "--host", "0.0.0.0", "--port", "8000"]
    deploy:
      mode: replicated  # the default; podman-compose reads replicas only when it is written out
      replicas: 2
    expose:
      - "8000"
    environment:
      <<: *deci-env
      DECI_API__API_KEYS: ${DECI_API_KEYS:-}
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status != 200)"]
      interval: 30s
      timeout: 5s
      retries: 3
      start_period: 20s

  proxy:
    # One port for every replica of `api`: nginx re-resolves the service name through Docker's
    # DNS (one address per replica) and spreads the requests over them (docker/nginx.conf).
    image: ${DECI_NGINX_IMAGE:-nginx:1.27-alpine}
    restart: unless-stopped
    volumes:
      - ./nginx.conf:/etc/nginx/conf.d/default.conf:ro
    ports:
      - "127.0.0.1:${DECI_PORT:-8000}:8000"
    depends_on:
      api:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/healthz"]
      interval: 30s
      timeout: 5s
      retries: 3
      start_period: 10s

  report:
    <<: *deci
    # Wakes every hour; on the 1st of a month (UTC, from 12:00 so that every time zone has finished
    # the month) it writes the previous month's report of each area once. `deci report` is idempotent,
    # so a restart or a rerun only rewrites the same files.
    command:
      - sh
      - -c
      - |
        while true; do
          if [ "$$(date -u +%d)" = "01" ] && [ "$$(date -u +%H)" -ge 12 ]; then
            month=$$(date -u -d "$$(date -u +%Y-%m-01) -1 day" +%Y-%m)
            for area in $${DECI_REPORT_AREAS:-messina}; do
              done_mark="/srv/deci/reports/$$area/$$month/.attempted"
              if [ ! -e "$$done_mark" ]; then
                deci report --area "$$area" --month "$$month" --out "/srv/deci/reports/{area}/{period}"
                echo "deci report $$area $$month: exit $$?"
                mkdir -p "$$(dirname "$$done_mark")" && touch "$$done_mark"
              fi
            done
          fi
          sleep 3600
        done
    environment:
      <<: *deci-env
      DECI_REPORT_AREAS: ${DECI_REPORT_AREAS:-messina}
    healthcheck:
      disable: true
    x-healthcheck-disabled: >-
      a scheduler loop that sleeps between hourly checks and serves nothing; each report's
      outcome is in its log line (docker compose logs report)

volumes:
  deci-var:
  deci-reports:
  deci-pg:
