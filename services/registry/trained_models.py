"""Reading models and artifacts back, with the weights checked against their sha256 on every load,
and :class:`WeightsGuard`: what a serving process knows about each model's stored weights."""

from __future__ import annotations

import hashlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pydantic import ValidationError
from sqlalchemy import func, select
from sqlalchemy.orm import Session, undefer

from services.lru import LRU
from services.registry.tables import Artifact, Model
from services.spec import JobSpec


class WeightsCorrupt(RuntimeError):
    """Stored weights no longer hash to the sha256 recorded when they were registered."""


class WeightsNotAPolicy(WeightsCorrupt):
    """Stored weights hash to their registered sha256 but are not a policy file this service reads
    (the sha256 was replaced along with them, or the model was registered from a bad file)."""


class SpecUnreadable(ValueError):
    """A model's stored spec does not validate against this version's JobSpec (it was trained by
    a version whose spec had other fields or bounds)."""


def get_model(session: Session, model_id: str) -> Model | None:
    return session.get(Model, model_id)


@dataclass
class _Row:
    read_at: float  # monotonic time of the read
    model: Model
    rereading: bool = False  # a request is reading it again now


class ModelRows:
    """Registered model rows by id for the serving routes, each read again at most every
    ``fresh_s`` seconds (0: on every call), as :class:`WeightsGuard` re-reads the weights: a model's
    row is written once, at registration, and reading it was a third of a warm ``/predict``'s CPU.
    While one request reads a row again the others go on with the one they have (one read per
    window, not one per request that arrives during it). Rows are detached from the session that
    read them (their deferred columns, the weights and the curve, are read by queries of their own);
    ids with no row are never cached, so a model registered a moment ago is found at once. Safe to
    share between request threads."""

    def __init__(self, fresh_s: float, capacity: int = 1024) -> None:
        self.fresh_s = fresh_s
        self._rows: LRU[str, _Row] = LRU(capacity)
        self._lock = threading.Lock()

    def fresh(self, model_id: str) -> Model | None:
        """The row if it was read less than ``fresh_s`` ago (or is being read again), else None
        (no SQL)."""
        with self._lock:
            hit = self._rows.peek(model_id)
            if hit is None or not self._current(hit):
                return None
            self._rows.get(model_id)  # now the most recently used
            return hit.model

    def _current(self, hit: _Row) -> bool:
        if self.fresh_s <= 0:
            return False
        return hit.rereading or time.monotonic() - hit.read_at < self.fresh_s

    def get(self, session: Session, model_id: str) -> Model | None:
        with self._lock:
            hit = self._rows.get(model_id)
            if hit is not None:
                if self._current(hit):
                    return hit.model
                hit.rereading = True
        try:
            row = get_model(session, model_id)
        except BaseException:
            with self._lock:
                if hit is not None:  # the next request tries again
                    hit.rereading = False
            raise
        with self._lock:
            if row is None:
                self._rows.pop(model_id)
                return None
            session.expunge(row)
            self._rows.put(model_id, _Row(time.monotonic(), row))
        return row


def list_models(session: Session, limit: int, offset: int) -> tuple[list[Model], int]:
    total = session.scalar(select(func.count()).select_from(Model)) or 0
    rows = session.scalars(
        select(Model).order_by(Model.created_at.desc(), Model.id).limit(limit).offset(offset)
    ).all()
    return list(rows), total


def model_spec(model: Model) -> JobSpec:
    """The spec the model was trained with, as this version reads it."""
    try:
        return JobSpec.model_validate(model.spec)
    except ValidationError as exc:
        raise SpecUnreadable(
            f"model {model.id} was trained with a spec this version cannot read; re-train it"
        ) from exc


def load_weights(session: Session, model: Model) -> bytes:
    weights = session.scalar(select(Model.weights).where(Model.id == model.id)) or b""
    actual = hashlib.sha256(weights).hexdigest()
    if actual != model.weights_sha256:
        raise WeightsCorrupt(
            f"weights of model {model.id} hash to sha256 {actual}, not the registered "
            f"{model.weights_sha256}: they were altered or damaged in storage; refusing to load "
            "them. Re-train the job or restore the database from a backup."
        )
    return weights


def get_artifact(session: Session, job_id: str, name: str) -> Artifact | None:
    return session.scalars(
        select(Artifact)
        .where(Artifact.job_id == job_id, Artifact.name == name)
        .options(undefer(Artifact.data))
    ).one_or_none()


# What is wrong with some bytes as the policy file of a model whose registered spec is the second
# argument, or None if they are one. The registry knows no learning code: the process that serves
# policies passes its reader's check in.
PolicyFileCheck = Callable[[bytes, dict[str, Any]], str | None]


@dataclass
class _Known:
    verified_at: float | None = None  # monotonic time of the read that last hashed right
    file_checked: bool = False
    problem: str | None = None  # the policy-file check's verdict on these bytes, once known
    rechecking: bool = False  # a request is re-reading them now


class WeightsGuard:
    """Which models' stored weights were lately read back and found intact, per (id, sha256).

    A policy cached for serving was loaded from bytes that hashed right, but the stored bytes can be
    altered afterwards. :meth:`verified` re-reads and re-hashes them when the last check is older
    than ``recheck_s`` (0: on every call), so alterations are refused within that window; between
    checks a request costs a dictionary look-up. While one request re-checks, the others go on
    with the previous result (one read per window, not a burst of them). A change of the row's
    sha256 is a new key and is checked at once.

    Bytes that hash right are checked once as a policy file (``check_file``) and the verdict is
    remembered: bytes with a given sha256 are always the same bytes. Memory is bounded: the least
    recently used of more than ``capacity`` entries are forgotten (and so checked again when next
    used). Safe to share between request threads.
    """

    def __init__(self, recheck_s: float, check_file: PolicyFileCheck, capacity: int = 4096) -> None:
        self.recheck_s = recheck_s
        self._check_file = check_file
        self._known: LRU[tuple[str, str], _Known] = LRU(capacity)
        self._lock = threading.Lock()

    def _entry(self, key: tuple[str, str]) -> _Known:
        """The entry of ``key``, made if needed and marked most recently used (hold the lock)."""
        return self._known.setdefault(key, _Known)

    def verified(self, session: Session, model: Model) -> bytes | None:
        """Raise :class:`WeightsCorrupt` (or :class:`WeightsNotAPolicy`) if the model's stored
        weights are not intact, checking them again if the last check is older than ``recheck_s``.
        Returns the weights when it read them, None when a recent check vouches for them."""
        key = (model.id, model.weights_sha256)
        with self._lock:
            entry = self._entry(key)
            if entry.problem is not None:
                raise WeightsNotAPolicy(entry.problem)
            if self._vouched(entry):
                return None
            if entry.verified_at is not None and self.recheck_s > 0:
                entry.rechecking = True
        try:
            return self.load(session, model)
        finally:
            with self._lock:
                entry.rechecking = False

    def fresh(self, model: Model) -> bool:
        """Whether a recent check vouches for the model's weights: :meth:`verified` would read
        nothing and return None."""
        key = (model.id, model.weights_sha256)
        with self._lock:
            entry = self._known.peek(key)
            if entry is None or entry.problem is not None or not self._vouched(entry):
                return False
            self._known.get(key)  # now the most recently used
            return True

    def _vouched(self, entry: _Known) -> bool:
        if entry.verified_at is None or self.recheck_s <= 0:
            return False
        return entry.rechecking or time.monotonic() - entry.verified_at < self.recheck_s

    def load(self, session: Session, model: Model) -> bytes:
        """The model's weights, hash-checked now and checked as a policy file once per sha256."""
        key = (model.id, model.weights_sha256)
        started = time.monotonic()
        try:
            weights = load_weights(session, model)
        except WeightsCorrupt:
            with self._lock:
                self._entry(key).verified_at = None  # no request may rely on an older check
            raise
        with self._lock:
            entry = self._entry(key)
            known, problem = entry.file_checked, entry.problem
        if not known:
            problem = self._check_file(weights, model.spec)
            if problem is not None:
                problem = (
                    f"weights of model {model.id} hash to their registered sha256 "
                    f"{model.weights_sha256} but are not a policy file this service reads "
                    f"({problem}): the registered hash was replaced along with them, or the model "
                    "was registered from a bad file; refusing to load or serve them. Re-train the "
                    "job or restore the database from a backup."
                )
        with self._lock:
            entry = self._entry(key)
            entry.file_checked, entry.problem = True, problem
            if problem is None:
                entry.verified_at = started
        if problem is not None:
            raise WeightsNotAPolicy(problem)
        return weights
