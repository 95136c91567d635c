"""``run_job``: the RQ task. A queued job id in, a trained and registered model out.

The job runs in the worker process itself (RQ's SimpleWorker, see ``worker/__main__.py``), so
torch is never used across a fork. A heartbeat thread writes the latest progress and a fresh
heartbeat every ``heartbeat_s``; when the registry says the job is no longer this attempt's
(cancelled, or failed by the reaper) the thread flags it and training stops at the next rollout.
"""

from __future__ import annotations

import io
import json
import logging
import os
import socket
import tempfile
import threading
import time
from functools import cache
from pathlib import Path
from typing import Any

import torch
from rq.timeouts import JobTimeoutException
from sqlalchemy.orm import Session, sessionmaker

from services.calibration.fit import DegeneratePoints
from services.calibration.from_policy import calibrate
from services.learning.evaluation import held_out_targets, run_episodes
from services.learning.policy import Policy, load_policy
from services.learning.training import TrainResult, train
from services.outputs.jsonable import json_default
from services.outputs.plots import curve_title, plot_learning_curve
from services.outputs.recording import write_recording
from services.registry import jobs
from services.registry import model_calibration as stored_calibration
from services.registry.db import make_engine, make_sessionmaker
from services.registry.tables import Job
from services.registry.trained_models import get_model, load_weights
from services.settings import Settings, get_settings
from services.spec import JobSpec
from services.task.env import model_geometry

log = logging.getLogger("handeye.worker")


@cache
def _sessions(database_url: str, busy_timeout_s: float) -> sessionmaker[Session]:
    return make_sessionmaker(make_engine(database_url, busy_timeout_s))


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


class Heartbeat(threading.Thread):
    def __init__(self, sessions: sessionmaker[Session], job_id: str, attempt: int, interval_s: float):
        super().__init__(name=f"heartbeat-{job_id}", daemon=True)
        self.sessions, self.job_id, self.attempt, self.interval_s = sessions, job_id, attempt, interval_s
        self.lost = threading.Event()  # the job is no longer ours: stop training
        self._done = threading.Event()
        self._wake = threading.Event()
        self._progress: dict[str, Any] | None = None

    def report(self, progress: dict[str, Any]) -> None:
        self._progress = progress
        self._wake.set()

    def should_stop(self) -> bool:
        return self.lost.is_set()

    def run(self) -> None:
        while not self._done.is_set():
            progress, self._progress = self._progress, None
            try:
                with self.sessions() as session:
                    ours = jobs.heartbeat(session, self.job_id, self.attempt, progress)
                    session.commit()
                if not ours:
                    self.lost.set()
                    return
            except Exception as exc:  # a database blip: keep training, try again next beat
                log.warning("heartbeat failed: %s", exc, extra={"job_id": self.job_id})
            self._wake.wait(self.interval_s)
            self._wake.clear()

    def stop(self) -> None:
        self._done.set()
        self._wake.set()
        self.join(timeout=10)


def run_job(job_id: str) -> str | None:
    """Train, evaluate, record and register one job; returns the model id (None if skipped)."""
    settings = get_settings()
    sessions = _sessions(settings.database_url, settings.sqlite_busy_timeout_s)
    with sessions() as session:
        attempt = jobs.claim(session, job_id, worker_name())
        session.commit()
        job = session.get(Job, job_id)
    if attempt is None or job is None:
        log.info("job is not queued any more; skipped", extra={"job_id": job_id})
        return None
    log.info("job started", extra={"job_id": job_id, "attempt": attempt, "worker": worker_name()})
    beat = Heartbeat(sessions, job_id, attempt, settings.heartbeat_s)
    beat.start()
    try:
        torch.set_num_threads(1)
        spec = JobSpec.model_validate(job.spec)
        init = _warm_start_policy(sessions, spec)
        result = train(spec, progress=beat.report, should_stop=beat.should_stop, init=init)
        if beat.should_stop():
            log.info("job stopped: cancelled or reaped", extra={"job_id": job_id})
            return None
        registration = _registration(job_id, spec, result, settings)
        with sessions() as session:
            model_id = jobs.succeed(session, job_id, attempt, registration)
            session.commit()
    except BaseException as exc:
        with sessions() as session:
            jobs.fail(session, job_id, attempt, _reason(exc, settings, job.spec))
            session.commit()
        log.exception("job failed", extra={"job_id": job_id})
        raise
    finally:
        beat.stop()
    if model_id is None:
        log.info(
            "trained, but the job was cancelled or reaped meanwhile; nothing registered",
            extra={"job_id": job_id},
        )
        return None
    log.info(
        "job succeeded",
        extra={"job_id": job_id, "model_id": model_id, "success_rate": result.metrics["success_rate"]},
    )
    return model_id


def _warm_start_policy(sessions: sessionmaker[Session], spec: JobSpec) -> Policy | None:
    """The registered policy a warm-started job begins from (its weights' sha256 checked)."""
    if spec.warm_start is None:
        return None
    model_id = spec.warm_start.model_id
    with sessions() as session:
        model = get_model(session, model_id)
        if model is None:
            raise LookupError(f"warm_start.model_id {model_id!r}: no such model in the registry (deleted?)")
        weights = load_weights(session, model)
    return load_policy(io.BytesIO(weights))


def _reason(exc: BaseException, settings: Settings, spec: dict[str, Any]) -> str:
    if isinstance(exc, JobTimeoutException):
        limit_s = settings.job_timeout_s(spec["budget"]["max_seconds"], spec["eval_episodes"])
        return (
            f"the job ran past its hard limit of {limit_s} s (budget.max_seconds plus "
            "HANDEYE_JOB_TIMEOUT_MARGIN_S for evaluation, recording and calibration); lower "
            "eval_episodes or HANDEYE_CALIBRATION_TARGETS, or raise HANDEYE_JOB_TIMEOUT_MARGIN_S"
        )
    if isinstance(exc, (KeyboardInterrupt, SystemExit)):
        return "the worker was shut down mid-job (SIGINT or SIGTERM); resubmit the job"
    if isinstance(exc, MemoryError):
        return (
            "the worker ran out of memory; lower the algorithm's n_envs (ppo.n_envs, sb3.<peer>.n_envs) "
            "or ppo.rollout_steps"
        )
    return f"{type(exc).__name__}: {exc} (the worker log has the traceback under this job id)"


def _registration(job_id: str, spec: JobSpec, result: TrainResult, settings: Settings) -> jobs.Registration:
    t0 = time.perf_counter()
    camera = spec.camera.pose()
    n = min(settings.recorded_episodes, spec.eval_episodes)
    episodes = run_episodes(
        result.policy, spec, held_out_targets(spec, n, spec.eval_seed), spec.eval_seed, camera, keep_steps=n
    )  # on the camera the recording names: a randomised spec would otherwise draw one per episode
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
    calibration = calibration_record(job_id, result.policy, spec, settings)
    metrics = _finite(result.metrics)
    final_progress = {
        "episodes": metrics["episodes"],
        "env_steps": metrics["env_steps"],
        "rolling_success": metrics["final_rolling_success"],
        "mean_return": metrics["mean_return"],
        "elapsed_s": metrics["train_seconds"],
        "eta_s": 0.0,
        # the stop rule's last check of the deterministic policy (None without a stop rule)
        "validation_success": (metrics["validation"] or {}).get("success_rate"),
        "validation_median_error_mm": (metrics["validation"] or {}).get("median_error_mm"),
        "validation_sim": (metrics["validation"] or {}).get("sim"),
    }
    return jobs.Registration(
        algorithm=spec.algorithm,
        dimension=spec.dimension,
        spec=spec.model_dump(mode="json"),
        metrics=metrics,
        curve=_finite(result.curve),
        geometry=model_geometry(spec),
        weights=weights.getvalue(),
        artifacts={
            "recording.mcap": ("application/octet-stream", recording),
            "curve.png": ("image/png", png),
        },
        progress=final_progress,
        calibration=calibration,
    )


def calibration_record(job_id: str, policy: Policy, spec: JobSpec, settings: Settings) -> dict[str, Any]:
    """What the registry stores as the model's calibration: ``T_base_cam`` fitted from the policy's
    episodes and its accuracy (status ok), or why there is none (status unavailable).

    It never fails the job: the policy is worth registering without a calibration. The one
    exception is RQ's hard timeout, which stops the job here as anywhere else.
    """
    t0 = time.perf_counter()
    try:
        report = calibrate(
            policy, spec, settings.calibration_targets, spec.eval_seed, n_touches=settings.calibration_touches
        )
    except JobTimeoutException:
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
    return _finite({"status": stored_calibration.OK, **report, "seconds": seconds})


def _finite(value: Any) -> Any:
    """A JSON-ready copy: PostgreSQL's json type refuses NaN and infinities, so they become null."""
    return json.loads(json.dumps(value, default=json_default), parse_constant=lambda _: None)
