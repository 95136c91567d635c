"""What every learner shares: the :class:`Policy` interface, the :data:`Episode` and
:class:`Rollout` records a learner reports while it trains, and the policy file.

Every algorithm saves one file format: a torch file holding a dict ``{"format":
"handeye-policy/1", "algorithm", "spec", ...}``, the rest being what that algorithm needs to rebuild
its network (tensors and plain data only). It is read with ``weights_only=True``, so loading a file
runs no code from it. ``services.learning.learners.load_policy`` reads any of them. This module is
the leaf every learner imports: it imports none of them.
"""

from __future__ import annotations

import io
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Protocol, TypedDict

import numpy as np
import torch

POLICY_FORMAT = "handeye-policy/1"

PolicyFile = str | Path | BinaryIO


class Actor(Protocol):
    """What running episodes needs of a policy (evaluation, calibration): deterministic actions."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Action(s) in [-1, 1] for one observation or a batch of them."""


# A policy call's rows are padded to a multiple of this. torch's CPU matrix product rounds a row
# alike in every batch whose row count is a multiple of its kernel's tile (4 rows on the machine
# measured, torch 2.13 on AMD EPYC; a batch of one takes another kernel altogether): 16 leaves room
# for wider tiles. tests/services/serving/test_predict_batching.py checks it on the machine that runs
# the tests.
POLICY_ROWS = 16


def act_padded(policy: Actor, obs: np.ndarray) -> np.ndarray:
    """``policy.act`` on ``obs`` padded with zero rows to a multiple of POLICY_ROWS: each row's
    action is then the same bits whatever the other rows are (an episode's result does not depend
    on which episodes run beside it)."""
    n = len(obs)
    pad = -n % POLICY_ROWS
    if pad:
        obs = np.concatenate([obs, np.zeros((pad, obs.shape[1]), obs.dtype)])
    return policy.act(obs)[:n]


class Policy(Actor, Protocol):
    """A trained policy: deterministic actions for the environment's observations, and the job
    spec it was trained for (which fixes the observations it understands)."""

    spec: dict[str, Any]  # the JSON of the JobSpec it was trained for
    algorithm: str  # one of services.spec.ALGORITHMS

    def save(self, path: PolicyFile) -> None:
        """Write the policy file (:func:`save_policy_file`)."""


# A finished training episode, as every learner reports it. The functional form because
# "return" is a Python keyword.
Episode = TypedDict(
    "Episode",
    {"return": float, "steps": int, "success": bool, "final_error_m": float, "unsettled_moves": int},
)


def episode_record(ep_return: float, steps: int, info: dict[str, Any]) -> Episode:
    """The record of an episode that ended with the environment's ``info``."""
    return {
        "return": float(ep_return),
        "steps": int(steps),
        "success": bool(info["success"]),
        "final_error_m": float(info["ttd_m"]),
        "unsettled_moves": int(info["unsettled_moves"]),
    }


@dataclass
class Rollout:
    """What one rollout (or, for the SB3 peers, one report interval) produced, for the caller's
    bookkeeping."""

    episodes: list[Episode]  # the episodes that finished in it
    env_steps: int
    seconds: float
    losses: dict[str, float]


# Called after every rollout with the live policy; training stops when it returns False.
OnRollout = Callable[[Rollout, Policy], bool]


def save_policy_file(path: PolicyFile, algorithm: str, spec: dict[str, Any], payload: dict[str, Any]) -> None:
    """Write a policy file: the header, then ``payload`` (the algorithm's shape and tensors) in
    its own order, so the same policy always saves to the same bytes."""
    torch.save({"format": POLICY_FORMAT, "algorithm": algorithm, "spec": spec, **payload}, path)


def read_policy_file(file: PolicyFile) -> dict[str, Any]:
    """The dict a policy file holds, read without running any code from it."""
    return torch.load(file, map_location="cpu", weights_only=True)


def policy_file_problem(data: bytes, registered_spec: dict[str, Any] | None = None) -> str | None:
    """What keeps ``data`` from being a policy file this version reads, or None if it is one: a
    torch file (read with ``weights_only``: no code runs) holding a dict with the format header,
    one of the algorithms and a spec; with ``registered_spec``, that very spec (the registry row's:
    another model's policy under this model's row would be served against the wrong box). The CLI
    and the API refuse foreign files with this reason."""
    from services.spec import ALGORITHMS

    try:
        with warnings.catch_warnings():  # torch warns about a pickle's protocol before refusing it
            warnings.simplefilter("ignore")
            saved = read_policy_file(io.BytesIO(data))
    except Exception:  # torch raises UnpicklingError, RuntimeError, EOFError... for what it did not write
        return "torch cannot read it (corrupt, truncated or another kind of file)"
    if not isinstance(saved, dict):
        return f"it holds a {type(saved).__name__}"
    if saved.get("format") != POLICY_FORMAT or saved.get("algorithm") not in ALGORITHMS:
        return f"it holds a dict of format {saved.get('format')!r}, algorithm {saved.get('algorithm')!r}"
    if not isinstance(saved.get("spec"), dict):
        return f"it holds a {POLICY_FORMAT!r} dict without its spec"
    if registered_spec is not None and saved["spec"] != registered_spec:
        differ = sorted(
            k for k in {*saved["spec"], *registered_spec} if saved["spec"].get(k) != registered_spec.get(k)
        )
        return (
            f"it is the policy of another spec: its {', '.join(differ)} differ from the registered "
            "model's (another model's weights under this one's row)"
        )
    return None
