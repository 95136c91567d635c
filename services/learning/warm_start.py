"""Whether a trained model can warm-start a job: the API checks it when a job is submitted, and
training again before it starts. Apart from the training code so the API can ask without loading
torch's learners (this module needs the spec and the task's target box only)."""

from __future__ import annotations

import numpy as np

from services.spec import JobSpec
from services.task.env import target_box


class WarmStartMismatch(ValueError):
    """The model named for a warm start cannot start this job (the message says why)."""


def warm_start_problem(source: JobSpec, spec: JobSpec) -> str | None:
    """Why a model trained for ``source`` cannot warm-start a job for ``spec`` (None: it can).
    The dimension, the target box and the network size fix the network's inputs and shape."""
    if source.algorithm != "ppo" or spec.algorithm != "ppo":
        return (
            f"warm start is for algorithm 'ppo' (ours); the model is {source.algorithm!r}, "
            f"this job {spec.algorithm!r}"
        )
    lo, hi = target_box(source)
    lo_job, hi_job = target_box(spec)
    if (source.dimension, source.ppo.hidden) != (spec.dimension, spec.ppo.hidden) or not (
        np.allclose(lo, lo_job) and np.allclose(hi, hi_job)
    ):
        return (
            f"the model was trained for dimension {source.dimension}, target box {_rounded_m(lo)} to "
            f"{_rounded_m(hi)} m, ppo.hidden {source.ppo.hidden}; this job has {spec.dimension}, "
            f"{_rounded_m(lo_job)} to {_rounded_m(hi_job)} m, {spec.ppo.hidden}: a warm start needs the same"
        )
    return None


def _rounded_m(p_m: np.ndarray) -> list[float]:
    return np.round(p_m, 4).tolist()  # to the 0.1 mm, for messages
