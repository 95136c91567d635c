#!/usr/bin/env bash
# The README's curl walkthrough against a running service: submit a small 2-D job, poll it until
# it finishes, look at the model, ask for joint goals, fetch the recording and the curve; then the
# closed loop: one /act step, `handeye drive` on a simulated cell whose camera the service never
# sees, the calibration it posted, exported for easy_handeye2 and ROS 2, and used by /predict.
#   scripts/walkthrough.sh [BASE_URL]        (default http://127.0.0.1:8000)
# Needs curl, python3 (standard library only, for reading JSON) and, for the closed loop, the
# project installed (.venv, as scripts/serve.sh makes it). Exits non-zero on failure.
set -euo pipefail
cd "$(dirname "$0")/.."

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

JOB='{"dimension": 2, "sim": "kinematic", "seed": 0, "budget": {"max_seconds": 150}, "eval_episodes": 200}'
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

# -- the closed loop: a robot outside the service, whose camera pose nobody told it ------------
PY=python3
[[ -x .venv/bin/python ]] && PY=.venv/bin/python
HANDEYE=(handeye)
[[ -x .venv/bin/handeye ]] && HANDEYE=(.venv/bin/handeye)

# What a cell at the home pose measures: the target above, and the needle tip, both as its camera
# sees them (here the model's own camera stands in for the cell's).
ACT="$("$PY" - "$OUT/model" "$TARGET" <<'PY'
import json, sys
import numpy as np
from services.task.camera import CameraPose
from services.robot import kinematics
m = json.load(open(sys.argv[1]))
camera = CameraPose.from_quaternion(**m["camera_pose_base"])
tip_cam_m = camera.to_camera(kinematics.fk(m["home_joints_rad"])[0])
print(json.dumps({"target_cam_m": [float(v) for v in sys.argv[2].split(",")],
                  "tip_cam_m": np.round(tip_cam_m, 6).tolist(), "joints_rad": m["home_joints_rad"],
                  "prev_action": None, "camera_noise_mm": 0.2}))
PY
)"
say curl -s -X POST "$BASE/models/$MODEL_ID/act" -d "'$ACT'"
curl -sS -X POST "$BASE/models/$MODEL_ID/act" -H 'Content-Type: application/json' -d "$ACT" | python3 -m json.tool

say handeye drive --api "$BASE" --model "$MODEL_ID" --targets 10 --camera-offset-deg 10 --camera-offset-m 0.05 --noise-mm 0.2 --seed 0 --touches 10
HANDEYE_API_KEY="${HANDEYE_API_KEY:-}" "${HANDEYE[@]}" drive --api "$BASE" --model "$MODEL_ID" --targets 10 \
    --camera-offset-deg 10 --camera-offset-m 0.05 --noise-mm 0.2 --seed 0 --touches 10 \
    2> "$OUT/drive.err" > "$OUT/drive" || { cat "$OUT/drive.err"; exit 1; }
tr '\r' '\n' < "$OUT/drive.err" | grep -E '^ *target [0-9]+/' || true
tail -1 "$OUT/drive" | python3 -c 'import json, sys; d = json.load(sys.stdin); d.pop("episodes")
print(json.dumps({k: d[k] for k in ("reached_fraction", "median_error_mm", "mean_steps", "calibration_id",
    "n_samples", "n_inliers", "rotation_error_deg", "translation_error_mm", "rotation_sigma_deg",
    "translation_sigma_mm", "touch_median_error_mm", "act_latency_ms_p50")}, indent=1))'
CAL_ID="$(tail -1 "$OUT/drive" | json 'd["calibration_id"]')"
[[ "$CAL_ID" != None ]] || { echo "no calibration: $(tail -1 "$OUT/drive" | json 'd["calibration_error"]')"; exit 1; }

say curl -s "$BASE/calibrations/$CAL_ID"
curl -sS "$BASE/calibrations/$CAL_ID" | python3 -c 'import json, sys; d = json.load(sys.stdin)
print(json.dumps({k: v for k, v in d.items() if k not in ("samples", "inlier_mask", "residuals_mm")}, indent=1))'
say curl -s "'$BASE/calibrations/$CAL_ID?format=easy_handeye'"
curl -sS "$BASE/calibrations/$CAL_ID?format=easy_handeye"
say curl -s "'$BASE/calibrations/$CAL_ID?format=ros2'"
curl -sS "$BASE/calibrations/$CAL_ID?format=ros2"; echo

# The same target as the cell's camera (turned and shifted, as drive drew it) sees it.
CELL_TARGET="$("$PY" - "$OUT/model" "$OUT/drive" "$TARGET" <<'PY'
import json, sys
from services.task.camera import CameraPose
m, d = json.load(open(sys.argv[1])), json.loads(open(sys.argv[2]).read().splitlines()[-1])
nominal = CameraPose.from_quaternion(**m["camera_pose_base"])
cell_camera = nominal.moved(d["camera_rotation_deg"], d["camera_shift_m"])
p_base_m = nominal.to_base([float(v) for v in sys.argv[3].split(",")])
print(",".join(f"{v:.6f}" for v in cell_camera.to_camera(p_base_m)))
PY
)"
say curl -s "'$BASE/predict?model_id=$MODEL_ID&target=$CELL_TARGET&mode=transform&calibration_id=$CAL_ID'"
curl -sS "$BASE/predict?model_id=$MODEL_ID&target=$CELL_TARGET&mode=transform&calibration_id=$CAL_ID" | python3 -m json.tool
