# DECI on one host: the live worker writes the store, the API serves it and the dashboard,
# and the report job writes last month's report on the 1st of each month.
#
#   docker compose -f docker/compose.yaml up -d                       # SQLite in the deci-var volume
#   docker compose -f docker/compose.yaml --profile postgres up -d    # with PostgreSQL (set DECI_DATABASE_URL, see README)
#
# Variables (a .env file beside this one, or the environment):
#   DECI_INGEST_ARGS   what `deci ingest` reads (default: the built-in simulator)
#   DECI_REPORT_AREAS  areas to report each month (default: messina)
#   DECI_DATABASE_URL  store URL (default: SQLite in the shared volume)
#   DECI_API_KEYS      SHA-256 digests of the read-only API tokens (needed: the API is not on loopback here)

name: deci

x-deci: &deci
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: deci:latest
  restart: unless-stopped
  volumes:
    - deci-var:/srv/deci/var
    - deci-reports:/srv/deci/reports
  environment: &deci-env
    DECI_CONFIG: /srv/deci/config/default.toml
    DECI_STORE__DATABASE_URL: ${DECI_DATABASE_URL:-sqlite:///var/deci.sqlite}
  depends_on:
    postgres:
      condition: service_healthy
      required: false

services:
  worker:
    <<: *deci
    command: ["sh", "-c", "exec deci ingest ${DECI_INGEST_ARGS:---source sim}"]
    healthcheck:
      disable: true

  api:
    <<: *deci
    command: ["deci", "serve", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      <<: *deci-env
      DECI_API__API_KEYS: ${DECI_API_KEYS:-}
    ports:
      - "127.0.0.1:8000:8000"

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

  postgres:
    image: postgres:16
    profiles: ["postgres"]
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

volumes:
  deci-var:
  deci-reports:
  deci-pg:
