# The `postgres` profile of compose.yaml for CI's docker-compose 1.29 (see .ci/compose.yaml):
#   docker-compose -p handeye-ci -f .ci/compose.yaml -f .ci/compose.postgres.yaml --profile postgres ...
# with POSTGRES_PASSWORD set (letters and digits). 1.29 merges `environment` and `depends_on`
# into compose.yaml's services.

services:
  postgres:
    image: handeye-ci/postgres:bookworm
    profiles: [postgres]
    environment:
      POSTGRES_USER: handeye
      POSTGRES_DB: handeye
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-}
    volumes:
      - postgres:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "--host", "127.0.0.1", "--username", "handeye", "--dbname", "handeye"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  api:
    environment:
      HANDEYE_DATABASE_URL: postgresql+psycopg2://handeye:${POSTGRES_PASSWORD}@postgres:5432/handeye
    depends_on:
      postgres:
        condition: service_healthy

  worker:
    environment:
      HANDEYE_DATABASE_URL: postgresql+psycopg2://handeye:${POSTGRES_PASSWORD}@postgres:5432/handeye
    depends_on:
      postgres:
        condition: service_healthy

volumes:
  postgres:
