# docker compose up --build --scale worker=4          (Docker Compose 2.24 or newer)
# The API on http://127.0.0.1:8000 (docs at /docs); the SQLite database in the `data` volume.
# Settings: `cp .env.example .env` and edit it; every HANDEYE_* line reaches the API and the workers.
# PostgreSQL instead of the SQLite file: the `postgres` profile; in .env set
#   COMPOSE_PROFILES=postgres
#   POSTGRES_PASSWORD=<letters and digits, e.g. from `openssl rand -hex 24`>
# and run the same command (or, without COMPOSE_PROFILES, add `--profile postgres` to every
# compose command). docs/operations.md, "Deployment with Docker Compose", has the rest.
name: handeye

# .env is read here, at run time, by compose on the host, and passed to the containers as their
# environment. It is never part of the image: .dockerignore keeps it (and the API key and
# passwords in it) out of the build context. Optional: without a .env, the defaults.
x-env-file: &env-file
  - path: .env
    required: false

# These win over .env (compose's `environment` beats `env_file`): where things are inside this
# stack. The last three are also taken from the shell, as before, e.g.
# `HANDEYE_API_KEY=... docker compose up`.
x-service-env: &service-env
  HANDEYE_DATA_DIR: /data
  HANDEYE_REDIS_URL: redis://redis:6379/0
  # Unset: the `postgres` service when POSTGRES_PASSWORD is set, else SQLite in /data. Set it to
  # use another PostgreSQL (the one workers on other machines share, say).
  HANDEYE_DATABASE_URL: ${HANDEYE_DATABASE_URL:-${POSTGRES_PASSWORD:+postgresql+psycopg2://handeye:${POSTGRES_PASSWORD}@postgres:5432/handeye}}
  HANDEYE_API_KEY: ${HANDEYE_API_KEY:-}
  HANDEYE_LOG_LEVEL: ${HANDEYE_LOG_LEVEL:-INFO}

services:
  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redis:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20

  # Only with the `postgres` profile. No host port: the API and the workers reach it on the
  # compose network. Without POSTGRES_PASSWORD the image refuses to start, saying so.
  postgres:
    image: postgres:17-alpine
    profiles: [postgres]
    environment:
      POSTGRES_USER: handeye
      POSTGRES_DB: handeye
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-}
    volumes:
      - postgres:/var/lib/postgresql/data
    healthcheck:
      # Over TCP: while the image initialises a new volume its server listens on the socket only,
      # and is then restarted; the socket would say "ready" too early.
      test: ["CMD", "pg_isready", "--host", "127.0.0.1", "--username", "handeye", "--dbname", "handeye"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  api:
    build: .
    image: handeye-rl:latest
    command: ["handeye", "serve", "--host", "0.0.0.0", "--port", "8000"]
    env_file: *env-file
    environment: *service-env
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - data:/data
    depends_on:
      redis:
        condition: service_healthy
      # required: false: ignored when the `postgres` profile is off.
      postgres:
        condition: service_healthy
        required: false
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=3)"]
      interval: 10s
      timeout: 5s
      start_period: 30s
      retries: 10
    # A small init as PID 1, passing signals on: a process that is PID 1 itself ignores a SIGTERM
    # that comes before it has set its handler (during its imports, seconds), and the stop then
    # waits out the whole grace period (docs/operations.md, "Stopping").
    init: true
    restart: unless-stopped

  worker:
    image: handeye-rl:latest
    command: ["python", "-m", "worker"]
    env_file: *env-file
    environment: *service-env
    volumes:
      - data:/data
    depends_on:
      redis:
        condition: service_healthy
      postgres:
        condition: service_healthy
        required: false
      api:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-m", "worker.health"]
      interval: 15s
      timeout: 10s
      start_period: 30s
      retries: 5
    # `docker compose down` (or stop, or a new image) sends SIGTERM, then SIGKILL after this long.
    # On SIGTERM a worker finishes its running job (RQ's warm shutdown) and takes no other; the
    # process then exits within seconds. 12m covers a job of the default
    # budget (budget.max_seconds 600 s) with its evaluation, recording and calibration, and that
    # exit. A longer job is killed at 12m: at the next `up` it fails with the reason, or runs again
    # from the start if its spec has "retries": 1. `docker compose down -t 30` stops sooner the
    # same way. Measured: docs/operations.md, "Stopping".
    stop_grace_period: 12m
    init: true  # as the API's: a SIGTERM while the worker starts up stops it at once
    restart: unless-stopped

volumes:
  data:
  redis:
  postgres:
