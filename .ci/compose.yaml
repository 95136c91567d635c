# compose.yaml as CI runs it on its machine (scripts/ci_docker.sh), with Debian's docker-compose
# 1.29 (Compose v2 cannot be installed there) and images built there (none can be pulled). The
# services, commands, health checks, volumes, dependencies, grace period and settings are
# compose.yaml's; tests/deploy/test_deploy_files.py compares the two. What 1.29 lacks, and so this file:
#   * top-level `name:`            -> `docker-compose -p handeye-ci`
#   * env_file with path/required  -> no env_file: CI has no .env; settings come from `environment`
#   * nested and `:+` interpolation (the URL built from POSTGRES_PASSWORD), depends_on's
#     `required: false`            -> the postgres service, its URL and the dependencies on it are
#                                     in compose.postgres.yaml, added with `-f` for that profile
#   * `up --wait`                  -> scripts/ci_docker.sh polls the health checks
# And the images: built from a local Debian base (PostgreSQL 15, Redis 7.0), not pulled, and
# the API on a spare host port.

x-service-env: &service-env
  HANDEYE_DATA_DIR: /data
  HANDEYE_REDIS_URL: redis://redis:6379/0
  HANDEYE_DATABASE_URL: ${HANDEYE_DATABASE_URL:-}
  HANDEYE_API_KEY: ${HANDEYE_API_KEY:-}
  HANDEYE_LOG_LEVEL: ${HANDEYE_LOG_LEVEL:-INFO}

services:
  redis:
    image: handeye-ci/redis:bookworm
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redis:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20

  api:
    image: handeye-rl:ci
    command: ["handeye", "serve", "--host", "0.0.0.0", "--port", "8000"]
    environment: *service-env
    ports:
      - "127.0.0.1:${CI_DOCKER_PORT:-8766}:8000"
    volumes:
      - data:/data
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=3)"]
      interval: 10s
      timeout: 5s
      start_period: 30s
      retries: 10
    init: true
    restart: unless-stopped

  worker:
    image: handeye-rl:ci
    command: ["python", "-m", "worker"]
    environment: *service-env
    volumes:
      - data:/data
    depends_on:
      redis:
        condition: service_healthy
      api:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-m", "worker.health"]
      interval: 15s
      timeout: 10s
      start_period: 30s
      retries: 5
    stop_grace_period: 12m
    init: true
    restart: unless-stopped

volumes:
  data:
  redis:
