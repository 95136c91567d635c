"""A trained job's registration: from ``train(spec)``'s result to what the registry stores (the
worker's last step before ``succeed``). The domain half of ``worker/tasks.py``: held-out episodes
recorded as MCAP, the learning curve drawn, the policy calibrated, every number made JSON-ready.
"""

from __future__ import annotations

import io
import json
import logging
import tempfile
import time
from pathlib import Path
from typing import Any

from services.calibration.fit import DegeneratePoints
from services.calibration.from_policy import calibrate
from services.learning.episodes import episode_seeds, run_episodes
from services.learning.evaluation import held_out_targets
from services.learning.policy import Policy
from services.learning.records import Progress
from services.learning.training import TrainResult
from services.outputs.jsonable import json_default
from services.outputs.plots import curve_title, plot_learning_curve
from services.outputs.recording import write_recording
from services.registry import jobs
from services.registry import model_calibration as stored_calibration
from services.settings import Settings
from services.spec import JobSpec
from services.task.env import model_geometry

log = logging.getLogger("handeye.worker")


def finish(
    job_id: str,
    spec: JobSpec,
    result: TrainResult,
    settings: Settings,
    reraise: tuple[type[BaseException], ...] = (),
) -> jobs.Registration:
    """What a trained job registers: the policy's weights, its metrics and learning curve, the
    recording of its first held-out episodes (MCAP), the curve's plot, and the calibration its
    episodes give (``calibration_record``). ``reraise``: what must still stop the job inside the
    calibration (the worker's hard timeout); any other failure there is recorded, not raised."""
    t0 = time.perf_counter()
    camera = spec.camera.pose()
    n = min(settings.recorded_episodes, spec.eval_episodes)
    targets_base_m = held_out_targets(spec, n, spec.eval_seed)
    seeds = episode_seeds(spec.eval_seed, n)
    # on the camera the recording names: a randomised spec would otherwise draw one per episode
    episodes = run_episodes(result.policy, spec, targets_base_m, seeds, camera, keep_steps=n)
    recording = write_recording(
        episodes, camera, {"job_id": job_id, "spec": spec.model_dump_json()}, spec.arm()
    )
    weights = io.BytesIO()
    result.policy.save(weights)
    with tempfile.TemporaryDirectory() as tmp:
        png = plot_learning_curve(
            result.curve, Path(tmp) / "curve.png", curve_title(spec, job_id)
        ).read_bytes()
    log.info("recorded", extra={"job_id": job_id, "episodes": n, "seconds": time.perf_counter() - t0})
    calibration = calibration_record(job_id, result.policy, spec, settings, reraise)
    metrics = finite(result.metrics)
    check = metrics["validation"] or {}  # the stop rule's last check (none without a stop rule)
    final_progress = Progress(
        episodes=metrics["episodes"],
        env_steps=metrics["env_steps"],
        rolling_success=metrics["final_rolling_success"],
        mean_return=metrics["mean_return"],
        elapsed_s=metrics["train_seconds"],
        eta_s=0.0,
        validation_success=check.get("success_rate"),
        validation_median_error_mm=check.get("median_error_mm"),
        validation_sim=check.get("sim"),
    )
    return jobs.Registration(
        algorithm=spec.algorithm,
        dimension=spec.dimension,
        spec=spec.model_dump(mode="json"),
        metrics=metrics,
        curve=finite(result.curve),
        geometry=model_geometry(spec),
        weights=weights.getvalue(),
        artifacts={
            "recording.mcap": ("application/octet-stream", recording),
            "curve.png": ("image/png", png),
        },
        progress=final_progress.model_dump(),
        calibration=calibration,
    )


def calibration_record(
    job_id: str,
    policy: Policy,
    spec: JobSpec,
    settings: Settings,
    reraise: tuple[type[BaseException], ...] = (),
) -> dict[str, Any]:
    """What the registry stores as the model's calibration: ``T_base_cam`` fitted from the policy's
    episodes and its accuracy (status ok), or why there is none (status unavailable).

    It never fails the job: the policy is worth registering without a calibration. The one
    exception is ``reraise`` (RQ's hard timeout, in the worker), which stops the job here as
    anywhere else.
    """
    t0 = time.perf_counter()
    try:
        report = calibrate(
            policy, spec, settings.calibration_targets, spec.eval_seed, n_touches=settings.calibration_touches
        )
    except reraise:
        raise
    except DegeneratePoints as exc:
        log.info("not calibrated: %s", exc, extra={"job_id": job_id})
        return stored_calibration.unavailable(str(exc))
    except Exception as exc:
        log.exception("calibration failed; registering the model without it", extra={"job_id": job_id})
        return stored_calibration.unavailable(
            f"the calibration failed ({type(exc).__name__}: {exc}); the model was registered "
            f"without one, and the worker log has the traceback under job id {job_id}"
        )
    seconds = time.perf_counter() - t0
    log.info(
        "calibrated",
        extra={
            "job_id": job_id,
            "seconds": round(seconds, 3),
            "pairs": report["pairs_used"],
            "touches": report["touches"],
            "rotation_error_deg": report["rotation_error_deg"],
            "translation_error_mm": report["translation_error_mm"],
            "touch_median_error_mm": report["touch_median_error_mm"],
        },
    )
    return finite({"status": stored_calibration.OK, **report, "seconds": seconds})


def finite(value: Any) -> Any:
    """A JSON-ready copy: PostgreSQL's json type refuses NaN and infinities, so they become null."""
    return json.loads(json.dumps(value, default=json_default), parse_constant=lambda _: None)
