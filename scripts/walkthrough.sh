#!/usr/bin/env bash
# The README's curl walkthrough against a running service: submit a small 1-D job, poll it until
# it finishes, look at the model, ask for joint goals, fetch the recording and the curve.
#   scripts/walkthrough.sh [BASE_URL]        (default http://127.0.0.1:8000)
# Needs curl and python3 (standard library only, for reading JSON). Exits non-zero on failure.
set -euo pipefail

BASE="${1:-${HANDEYE_BASE_URL:-http://127.0.0.1:8000}}"
TIMEOUT_S="${WALKTHROUGH_TIMEOUT_S:-900}"
AUTH=()
[[ -n "${HANDEYE_API_KEY:-}" ]] && AUTH=(-H "X-API-Key: ${HANDEYE_API_KEY}")
OUT="$(mktemp -d)"
trap 'rm -rf "$OUT"' EXIT

json() { python3 -c "import json,sys; d=json.load(sys.stdin); print(eval(sys.argv[1], {}, {'d': d}))" "$1"; }
say() { printf '\n\033[1m$ %s\033[0m\n' "$*"; }

say curl -s "$BASE/healthz"
curl -sS "$BASE/healthz"; echo

JOB='{"dimension": 1, "sim": "kinematic", "seed": 0,
      "budget": {"max_episodes": 100000, "max_seconds": 120, "stop_at_success": 0.95},
      "eval_episodes": 200, "ppo": {"rollout_steps": 1024}}'
KEY="walkthrough-$(date +%s)-$$"
say curl -s -X POST "$BASE/jobs" -H "'Content-Type: application/json'" -H "'Idempotency-Key: $KEY'" -d "'$JOB'"
curl -sS -D "$OUT/headers" -X POST "$BASE/jobs" "${AUTH[@]}" -H 'Content-Type: application/json' \
    -H "Idempotency-Key: $KEY" -d "$JOB" | tee "$OUT/created"; echo
grep -i '^location:' "$OUT/headers"
JOB_ID="$(json 'd["id"]' < "$OUT/created")"

say "polling curl -s $BASE/jobs/$JOB_ID until it finishes"
deadline=$((SECONDS + TIMEOUT_S))
while :; do
    curl -sS "$BASE/jobs/$JOB_ID" > "$OUT/job"
    status="$(json 'd["status"]' < "$OUT/job")"
    python3 -c 'import json, sys; d = json.load(sys.stdin); p = d["progress"] or {}
print(" ", d["status"], *(f"{k}={round(p[k], 3)}" for k in ("episodes", "rolling_success", "elapsed_s", "eta_s") if p.get(k) is not None))' < "$OUT/job"
    case "$status" in
        succeeded) break ;;
        failed|cancelled) echo "job $status: $(json 'd["error"]' < "$OUT/job")"; exit 1 ;;
    esac
    (( SECONDS < deadline )) || { echo "job still $status after ${TIMEOUT_S}s"; exit 1; }
    sleep 3
done
python3 -m json.tool < "$OUT/job"
MODEL_ID="$(json 'd["model_id"]' < "$OUT/job")"

say curl -s "$BASE/models/$MODEL_ID"
curl -sS "$BASE/models/$MODEL_ID" | tee "$OUT/model" | python3 -m json.tool

# A target 30 % along the model's box, expressed as its camera sees it (camera frame):
# p_cam = R_base_cam^T (p_base - position), R from the model's camera quaternion (w, x, y, z).
TARGET="$(python3 - "$OUT/model" <<'PY'
import json, sys
m = json.load(open(sys.argv[1]))
lo, hi = m["target_box_base_m"]["lo"], m["target_box_base_m"]["hi"]
p = [a + 0.3 * (b - a) for a, b in zip(lo, hi)]
w, x, y, z = m["camera_pose_base"]["quaternion_wxyz"]
R = [[1 - 2*(y*y + z*z), 2*(x*y - w*z), 2*(x*z + w*y)],
     [2*(x*y + w*z), 1 - 2*(x*x + z*z), 2*(y*z - w*x)],
     [2*(x*z - w*y), 2*(y*z + w*x), 1 - 2*(x*x + y*y)]]
d = [pi - ci for pi, ci in zip(p, m["camera_pose_base"]["position_m"])]
print(",".join(f"{sum(R[r][c] * d[r] for r in range(3)):.6f}" for c in range(3)))
PY
)"
say curl -s "$BASE/predict?model_id=$MODEL_ID&target=$TARGET"
curl -sS "$BASE/predict?model_id=$MODEL_ID&target=$TARGET" | tee "$OUT/predict" | python3 -m json.tool
[[ "$(json 'd["reached"]' < "$OUT/predict")" == "True" ]] || echo "note: the policy did not reach this target"

say curl -s -X POST "$BASE/predict" -d "'{\"model_id\": \"$MODEL_ID\", \"targets_cam_m\": [[$TARGET]]}'"
curl -sS -X POST "$BASE/predict" -H 'Content-Type: application/json' \
    -d "{\"model_id\": \"$MODEL_ID\", \"targets_cam_m\": [[$TARGET]]}" | python3 -m json.tool

say curl -s -o recording.mcap "$BASE/jobs/$JOB_ID/recording.mcap"
curl -sS "${AUTH[@]}" -o "$OUT/recording.mcap" -w '  %{http_code} %{content_type} %{size_download} bytes\n' "$BASE/jobs/$JOB_ID/recording.mcap"
say curl -s -o curve.png "$BASE/models/$MODEL_ID/curve.png"
curl -sS "${AUTH[@]}" -o "$OUT/curve.png" -w '  %{http_code} %{content_type} %{size_download} bytes\n' "$BASE/models/$MODEL_ID/curve.png"

say "a bad spec is refused with every bad field named:"
curl -sS -X POST "$BASE/jobs" "${AUTH[@]}" -H 'Content-Type: application/json' \
    -d '{"dimension": 4, "camera": {"quaternion_wxyz": [0, 0, 0, 0]}}' -w '\n  HTTP %{http_code}\n'
