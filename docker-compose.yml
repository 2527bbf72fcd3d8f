# ecoleaf with PostgreSQL, Redis and Celery workers.
#   ECOLEAF_SECRET_KEY=$(python3 -c 'import secrets; print(secrets.token_urlsafe(32))') docker compose up -d
#   docker compose run --rm api ecoleaf fleet create "My Fleet"
# Raw uploads and Parquet traces live in the `data` volume, shared by the api and the workers.
x-ecoleaf-env: &ecoleaf-env
  ECOLEAF_ENV: production
  ECOLEAF_SECRET_KEY: ${ECOLEAF_SECRET_KEY:?set ECOLEAF_SECRET_KEY to a long random string}
  ECOLEAF_DATABASE_URL: postgresql+psycopg://ecoleaf:${POSTGRES_PASSWORD:-ecoleaf}@postgres:5432/ecoleaf
  ECOLEAF_DATA_DIR: /data
  ECOLEAF_JOB_BACKEND: celery
  ECOLEAF_REDIS_URL: redis://redis:6379/0
  ECOLEAF_LIVE_BACKEND: redis  # live leaves reach the SSE clients of every api process through Redis pub/sub
  ECOLEAF_WORKERS: "2"
  ECOLEAF_MAX_UPLOAD_BYTES: "209715200"
  ECOLEAF_RATE_LIMIT_PER_MINUTE: "120"

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: ecoleaf
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-ecoleaf}
      POSTGRES_DB: ecoleaf
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U ecoleaf -d ecoleaf"]
      interval: 5s
      timeout: 3s
      retries: 20

  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redisdata:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20

  migrate:
    build: .
    command: ["ecoleaf", "migrate"]
    environment: *ecoleaf-env
    depends_on:
      postgres:
        condition: service_healthy

  api:
    build: .
    command: ["ecoleaf", "serve", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      <<: *ecoleaf-env
      ECOLEAF_RATE_LIMIT_BACKEND: redis  # one budget for every api process and replica
      PROMETHEUS_MULTIPROC_DIR: /metrics  # /metrics sums the api processes' counters (docs/operations.md)
    ports:
      - "8000:8000"
    volumes:
      - data:/data
    tmpfs:
      - /metrics  # empty at every start, as prometheus_client's multiprocess mode needs
    depends_on:
      migrate:
        condition: service_completed_successfully
      redis:
        condition: service_healthy

  worker:
    build: .
    command: ["ecoleaf", "worker"]
    environment: *ecoleaf-env
    volumes:
      - data:/data
    depends_on:
      migrate:
        condition: service_completed_successfully
      redis:
        condition: service_healthy

volumes:
  pgdata:
  redisdata:
  data:
