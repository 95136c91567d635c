name: ci

on:
  push:
  pull_request:

jobs:
  tests:
    runs-on: ubuntu-latest
    timeout-minutes: 30
    services:
      redis:
        image: redis:7-alpine
        ports: ["6379:6379"]
        options: --health-cmd "redis-cli ping" --health-interval 5s --health-retries 20
      postgres:
        image: postgres:15
        env:
          POSTGRES_HOST_AUTH_METHOD: trust
        ports: ["5432:5432"]
        options: --health-cmd pg_isready --health-interval 5s --health-retries 20
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: Install
        run: |
          pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
          pip install -e '.[test]'
      - name: Lint and format (ruff)
        run: |
          ruff check .
          ruff format --check .
      - name: Types (mypy)
        run: mypy
      - name: Tests (real Redis, SQLite and PostgreSQL)
        run: pytest -ra --durations=15

  compose:
    runs-on: ubuntu-latest
    timeout-minutes: 40
    steps:
      - uses: actions/checkout@v4
      - name: Build the image
        run: docker compose build
      - name: Bring the stack up (two workers) and wait for the health checks
        run: docker compose up --detach --scale worker=2 --wait --wait-timeout 300
      - name: Walkthrough against the stack
        run: scripts/walkthrough.sh http://127.0.0.1:8000
      - name: The CLI inside the image
        run: docker compose exec -T api handeye db upgrade
      - name: Logs
        if: always()
        run: docker compose logs --no-color --timestamps
      - name: Down
        if: always()
        run: docker compose down --volumes
