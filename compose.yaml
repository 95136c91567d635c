# docker compose up --build --scale worker=4
# The API on http://127.0.0.1:8000 (docs at /docs); the database and artifacts in the `data` volume.
name: handeye

x-service-env: &service-env
  HANDEYE_DATA_DIR: /data
  HANDEYE_REDIS_URL: redis://redis:6379/0
  HANDEYE_DATABASE_URL: ${HANDEYE_DATABASE_URL:-}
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

  api:
    build: .
    image: handeye-rl:latest
    command: ["handeye", "serve", "--host", "0.0.0.0", "--port", "8000"]
    environment: *service-env
    ports:
      - "127.0.0.1:8000:8000"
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
    restart: unless-stopped

  worker:
    image: handeye-rl:latest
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
    # Warm shutdown: RQ lets the current job finish, up to this long, before it is killed.
    stop_grace_period: 60s
    restart: unless-stopped

volumes:
  data:
  redis:
