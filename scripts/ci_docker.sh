#!/usr/bin/env bash
# CI: the README's Docker path, built and run on this machine. Builds the images (the service's
# Dockerfile, and Redis and PostgreSQL from a local Debian base: no registry is reachable here),
# brings the stack up with two workers, runs the README's walkthrough (scripts/walkthrough.sh)
# against the API container with SQLite and then with the `postgres` profile, and checks
# docs/operations.md's "Stopping" promise: a job running when the stack is stopped finishes and
# is registered, and the workers exit cleanly (and at once when stopped as they start). Tears
# the stack down (containers, networks, volumes) and keeps the images, so a second run on the same
# machine reuses every layer.
#   scripts/ci_docker.sh             (root: it installs packages and may start dockerd)
# Compose: Debian's docker-compose 1.29 with .ci/compose.yaml (and .ci/compose.postgres.yaml),
# compose.yaml's stack minus what 1.29 cannot read; see the head of .ci/compose.yaml.
set -euo pipefail
cd "$(dirname "$0")/.."

BASE_IMAGE="${CI_BASE_IMAGE:-handeye-ci/debian-bookworm}"
IMAGE=handeye-rl:ci
PROJECT=handeye-ci
WORK="$(mktemp -d)"
# Settings of the developer's or CI's shell must not reach the stack: the run is the defaults.
unset HANDEYE_DATABASE_URL HANDEYE_API_KEY POSTGRES_PASSWORD COMPOSE_PROFILES COMPOSE_FILE COMPOSE_PROJECT_NAME

# -- step timings ---------------------------------------------------------------------------------
TIMINGS=()
STEP=""
STEP_AT=$SECONDS
step() {
    [[ -n "$STEP" ]] && TIMINGS+=("$(printf '%5d s  %s' $((SECONDS - STEP_AT)) "$STEP")")
    STEP="$1"
    STEP_AT=$SECONDS
    [[ -z "$1" ]] || printf '\n\033[1m== %s\033[0m  (%s)\n' "$1" "$(date -u +%H:%M:%S)"
}

# -- teardown: the stack, the wheel server, and dockerd if this script started it -----------------
DOCKERD_PID=""
WHEELS_PID=""
SQLITE=(docker-compose -p "$PROJECT" -f .ci/compose.yaml)
POSTGRES=("${SQLITE[@]}" -f .ci/compose.postgres.yaml --profile postgres)
COMPOSE=("${SQLITE[@]}")  # the stack in use, for fail()
finish() {
    local rc=$?
    trap - EXIT
    step "teardown"
    if command -v docker-compose >/dev/null && docker info >/dev/null 2>&1; then
        # The postgres files name every container and volume of the project.
        POSTGRES_PASSWORD=x "${POSTGRES[@]}" down --volumes --remove-orphans --timeout 30 >/dev/null 2>&1 || true
        docker image prune --force >/dev/null 2>&1 || true  # untagged leftovers of rebuilds only
    fi
    if [[ -n "$WHEELS_PID" ]]; then kill "$WHEELS_PID" 2>/dev/null || true; fi
    if [[ -n "$DOCKERD_PID" ]]; then
        kill "$DOCKERD_PID" 2>/dev/null || true
        wait "$DOCKERD_PID" 2>/dev/null || true
    fi
    rm -rf "$WORK"
    step ""
    printf '\nscripts/ci_docker.sh step timings:\n'
    printf '%s\n' "${TIMINGS[@]}"
    printf '%5d s  in all: %s\n' "$SECONDS" "$([[ $rc == 0 ]] && echo passed || echo "FAILED (exit $rc)")"
    exit "$rc"
}
trap finish EXIT

# Everything compose knows of the stack that failed, then stop.
fail() {
    echo "FAILED: $*" >&2
    "${COMPOSE[@]}" ps >&2 || true
    "${COMPOSE[@]}" logs --no-color --timestamps --tail=150 >&2 || true
    exit 1
}

retry() {  # retry N COMMAND...: for network steps (apt, the mirror)
    local n="$1" i
    shift
    for ((i = 1; i <= n; i++)); do
        "$@" && return 0
        ((i < n)) && { echo "failed ($*); again in 5 s" >&2; sleep 5; }
    done
    return 1
}

free_port() {  # free_port PREFERRED: PREFERRED if nothing listens there on 127.0.0.1, else any free port
    python3 -c 'import socket, sys
for port in (int(sys.argv[1]), 0):
    try:
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(("127.0.0.1", port))
            print(s.getsockname()[1])
            break
    except OSError:
        pass' "$1"
}

# -- the tools ------------------------------------------------------------------------------------
step "tools: docker.io, docker-compose, debootstrap"
missing=()
command -v dockerd >/dev/null || missing+=(docker.io)
command -v docker-compose >/dev/null || missing+=(docker-compose)
command -v debootstrap >/dev/null || missing+=(debootstrap)
if ((${#missing[@]})); then
    echo "installing ${missing[*]}"
    retry 3 apt-get update -qq
    DEBIAN_FRONTEND=noninteractive retry 3 apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi
docker-compose version --short

step "dockerd"
if ! docker info >/dev/null 2>&1; then
    # No systemd here: the daemon as a child of this script, stopped by it at the end.
    dockerd > "$WORK/dockerd.log" 2>&1 &
    DOCKERD_PID=$!
    for _ in $(seq 60); do
        docker info >/dev/null 2>&1 && break
        kill -0 "$DOCKERD_PID" 2>/dev/null || { cat "$WORK/dockerd.log" >&2; exit 1; }
        sleep 1
    done
    docker info >/dev/null 2>&1 || { tail -30 "$WORK/dockerd.log" >&2; echo "dockerd did not answer in 60 s" >&2; exit 1; }
    echo "started dockerd (pid $DOCKERD_PID)"
fi
docker version --format 'docker server {{.Server.Version}}'

# -- the images -----------------------------------------------------------------------------------
step "base image $BASE_IMAGE (debootstrap, when missing)"
scripts/make_base_image.sh "$BASE_IMAGE"

# build TAG DOCKER-BUILD-ARGS...: --network host, so that a build reaches apt's mirror and PyPI as
# the host does, and the wheel server below on 127.0.0.1. Retried once (a download that broke off);
# the log is shown when it fails.
build() {
    local tag="$1" log="$WORK/build-${1//[:\/]/_}.log"
    shift
    if ! retry 2 docker build --network host --build-arg BASE_IMAGE="$BASE_IMAGE" -t "$tag" "$@" > "$log" 2>&1; then
        tail -60 "$log" >&2
        echo "docker build of $tag failed" >&2
        exit 1
    fi
    echo "$tag: $(grep -c '^Step ' "$log") steps, $(grep -c 'Using cache' "$log") from the cache," \
        "$(docker image inspect -f '{{.Size}}' "$tag" | awk '{printf "%d MB", $1 / 1e6}')"
}

step "images: $IMAGE (the Dockerfile), and redis and postgres (apt, from the base) alongside"
# In the background: these wait on downloads mostly, as the service's build does (a minute saved).
build handeye-ci/redis:bookworm -f .ci/docker/redis.Dockerfile .ci/docker &
REDIS_BUILD=$!
build handeye-ci/postgres:bookworm -f .ci/docker/postgres.Dockerfile .ci/docker &
POSTGRES_BUILD=$!
# torch 2.13.0's CPU build from this machine's pip find-links (download.pytorch.org, the
# Dockerfile's default, is not reachable here), served over HTTP to the build; everything else,
# torch's own dependencies too, from PyPI.
TORCH_ARGS=()
WHEELS_DIR="${CI_WHEELS_DIR:-${PIP_FIND_LINKS:-/opt/wheels}}"
WHEELS_DIR="${WHEELS_DIR%% *}"  # the first of pip's find-links
if compgen -G "$WHEELS_DIR/torch-2.13.0+cpu-*.whl" >/dev/null; then
    # A fixed port when it is free: the URL is a build argument of the torch layer, so a new port
    # would build that layer (2 minutes) again.
    WHEELS_PORT="$(free_port "${CI_WHEELS_PORT:-18765}")"
    python3 -m http.server "$WHEELS_PORT" --bind 127.0.0.1 --directory "$WHEELS_DIR" > "$WORK/wheels.log" 2>&1 &
    WHEELS_PID=$!
    for _ in $(seq 50); do curl -sf -o /dev/null "http://127.0.0.1:$WHEELS_PORT/" && break; sleep 0.1; done
    TORCH_ARGS=(--build-arg "TORCH_INDEX_URL=${CI_PIP_INDEX_URL:-https://pypi.org/simple}"
                --build-arg "TORCH_FIND_LINKS=http://127.0.0.1:$WHEELS_PORT/")
    echo "torch from $WHEELS_DIR"
fi
build "$IMAGE" "${TORCH_ARGS[@]}" .
# The CPU build, or the image carries CUDA's GBs.
docker run --rm "$IMAGE" python -c 'import torch; assert torch.version.cuda is None, torch.__version__; print("torch", torch.__version__)'
for pid in "$REDIS_BUILD" "$POSTGRES_BUILD"; do
    wait "$pid" || { echo "the redis or postgres image failed to build (its log above)" >&2; exit 1; }
done

# -- the stack ------------------------------------------------------------------------------------
PORT="${CI_DOCKER_PORT:-$(free_port 0)}"
export CI_DOCKER_PORT="$PORT"
BASE="http://127.0.0.1:$PORT"

# Every container of the project healthy (compose 1.29 has no `up --wait`).
wait_healthy() {
    local deadline=$((SECONDS + ${1:-300})) ids states
    while ((SECONDS < deadline)); do
        mapfile -t ids < <("${COMPOSE[@]}" ps -q)
        if ((${#ids[@]})); then
            states="$(docker inspect -f '{{.Name}} {{.State.Status}} {{if .State.Health}}{{.State.Health.Status}}{{end}}' "${ids[@]}")"
            if ! grep -qv ' running healthy$' <<<"$states"; then
                echo "$states"
                return 0
            fi
        fi
        sleep 2
    done
    echo "${states:-no containers}"
    return 1
}

# up; on a failure (a health check that timed out on a loaded machine, say), logs, down and once
# more before giving up.
up() {
    local attempt
    for attempt in 1 2; do
        if "${COMPOSE[@]}" up --detach --scale worker=2 && wait_healthy 300; then
            return 0
        fi
        ((attempt == 1)) || fail "the stack did not become healthy"
        echo "the stack did not become healthy; its logs, then once more:" >&2
        "${COMPOSE[@]}" logs --no-color --tail=60 >&2 || true
        "${COMPOSE[@]}" down --volumes --timeout 30
    done
}

walkthrough() {  # walkthrough DATABASE_KIND
    curl -sS "$BASE/healthz" | tee "$WORK/healthz"
    echo
    grep -q "\"detail\":\"$1 " "$WORK/healthz" || fail "the API does not say it uses $1"
    WALKTHROUGH_TIMEOUT_S=600 scripts/walkthrough.sh "$BASE" > "$WORK/walkthrough.log" 2>&1 \
        || { cat "$WORK/walkthrough.log"; fail "scripts/walkthrough.sh against the containers ($1)"; }
    # The answers are the README's; here, only what says it worked.
    grep -E 'succeeded episodes=|"success_rate"|HTTP 422|"reached_fraction"|"calibration_id"' "$WORK/walkthrough.log" || true
    echo "walkthrough passed against $BASE ($1)"
}

step "stack up, SQLite (docker-compose 1.29, .ci/compose.yaml, port $PORT)"
COMPOSE=("${SQLITE[@]}")
# A stack left by a run that was killed.
POSTGRES_PASSWORD=x "${POSTGRES[@]}" down --volumes --remove-orphans --timeout 30 >/dev/null 2>&1 || true
up
step "walkthrough against the containers, SQLite"
walkthrough sqlite
"${COMPOSE[@]}" down --volumes --timeout 60

step "stack up, PostgreSQL profile (.ci/compose.postgres.yaml too)"
POSTGRES_PASSWORD="$(python3 -c 'import secrets; print(secrets.token_hex(24))')"
export POSTGRES_PASSWORD
COMPOSE=("${POSTGRES[@]}")
up
step "walkthrough against the containers, PostgreSQL"
walkthrough postgresql

# -- docs/operations.md, "Stopping": a job running at `stop` finishes, the workers exit cleanly ----
step "stop while a job runs (docs/operations.md, Stopping)"
JOB='{"dimension": 2, "sim": "kinematic", "seed": 3, "eval_episodes": 50,
      "budget": {"max_seconds": 12, "stop_at_success": null}}'
JOB_ID="$(curl -sS -X POST "$BASE/jobs" -H 'Content-Type: application/json' -d "$JOB" \
    | python3 -c 'import json, sys; print(json.load(sys.stdin)["id"])')"
job_status() { curl -sS "$BASE/jobs/$JOB_ID" | python3 -c 'import json, sys; print(json.load(sys.stdin)["status"])'; }
for _ in $(seq 120); do
    [[ "$(job_status)" == running ]] && break
    sleep 0.5
done
[[ "$(job_status)" == running ]] || fail "job $JOB_ID never started running"
sleep 2  # into its training
mapfile -t WORKERS < <("${COMPOSE[@]}" ps -q worker)
STOP_AT=$SECONDS
STOP_EPOCH="$(date +%s.%N)"
# The whole stack, as a user stops it: the workers first (they depend on the API), then the rest.
"${COMPOSE[@]}" stop
STOP_S=$((SECONDS - STOP_AT))
for id in "${WORKERS[@]}"; do
    read -r code finished < <(docker inspect -f '{{.State.ExitCode}} {{.State.FinishedAt}}' "$id")
    printf 'worker %.12s exited %s, %.1f s after the stop began\n' "$id" "$code" \
        "$(python3 -c 'import sys; print(float(sys.argv[1]) - float(sys.argv[2]))' "$(date -d "$finished" +%s.%N)" "$STOP_EPOCH")"
    [[ "$code" == 0 ]] || fail "worker $id exited $code on SIGTERM (a SIGKILL at the grace period is 137)"
done
for id in "${WORKERS[@]}"; do docker logs "$id" 2>&1; done | grep -E "warm shut down|$JOB_ID" || true
# The job's end was written before the stop finished: it reads `succeeded` after a restart (of
# the API and what it needs; no worker, as none is needed to read a job).
"${COMPOSE[@]}" start redis postgres api
for _ in $(seq 60); do curl -sf -o /dev/null "$BASE/healthz" && break; sleep 1; done
status="$(job_status)"
[[ "$status" == succeeded ]] || fail "the job running at the stop is $status, not succeeded"
echo "job $JOB_ID (12 s budget) was running at the stop: stop took ${STOP_S} s (grace 12m), workers exited 0, job $status"

# And a worker stopped while it starts up (before its signal handlers exist): with compose's
# `init: true` it goes at once; as PID 1 itself it would ignore that SIGTERM and the stop would
# wait out the whole grace period (here cut to 30 s).
"${COMPOSE[@]}" start worker
sleep 1
STOP_AT=$SECONDS
"${COMPOSE[@]}" stop --timeout 30 worker
STOP_S=$((SECONDS - STOP_AT))
((STOP_S < 20)) || fail "workers stopped during their start-up took ${STOP_S} s: the SIGTERM was lost"
echo "workers stopped 1 s after their start: ${STOP_S} s"
