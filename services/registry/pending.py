"""Trained models the registry could not take yet, kept on the worker's disk until it can.

A job that finishes while the database is out (or its SQLite file is read-only) would lose hours
of training if the model only lived in memory: its worker retries the registration for
``HANDEYE_REGISTRATION_RETRY_S``, then writes it here, one zip per job attempt under
``<data_dir>/pending/``, and registers it (``register_pending``, every reaper pass and at start-up)
as soon as the database answers. The zip is plain: ``registration.json`` (everything but bytes),
``weights.pt`` and ``artifacts/<name>``; an operator can read it, or move it to another worker's
``pending/`` folder.
"""

from __future__ import annotations

import json
import logging
import os
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path

from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from services.registry.jobs import Registration, succeed

log = logging.getLogger("handeye.registry")

FOLDER = "pending"


@dataclass(frozen=True)
class Pending:
    """One kept model: the job attempt that trained it, the worker, and what ``succeed`` stores."""

    job_id: str
    attempt: int
    worker: str
    registration: Registration


def keep(data_dir: Path, pending: Pending) -> Path:
    """Write the model to ``data_dir/pending/`` (atomically: a crash leaves no half file)."""
    folder = data_dir / FOLDER
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{pending.job_id}.{pending.attempt}.zip"
    reg = asdict(pending.registration)
    artifacts = reg.pop("artifacts")
    weights = reg.pop("weights")
    meta = {
        "job_id": pending.job_id,
        "attempt": pending.attempt,
        "worker": pending.worker,
        "registration": reg,
        "artifact_media_types": {name: media for name, (media, _) in artifacts.items()},
    }
    tmp = path.with_suffix(".zip.tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("registration.json", json.dumps(meta))
        z.writestr("weights.pt", weights)
        for name, (_, data) in artifacts.items():
            z.writestr(f"artifacts/{name}", data)
    os.replace(tmp, path)
    return path


def read(path: Path) -> Pending:
    with zipfile.ZipFile(path) as z:
        meta = json.loads(z.read("registration.json"))
        artifacts = {
            name: (media, z.read(f"artifacts/{name}")) for name, media in meta["artifact_media_types"].items()
        }
        reg = Registration(**meta["registration"], weights=z.read("weights.pt"), artifacts=artifacts)
    return Pending(meta["job_id"], meta["attempt"], meta["worker"], reg)


def succeed_with(sessions: sessionmaker[Session], pending: Pending) -> str | None:
    """``jobs.succeed`` for the kept model, in a transaction of its own: the model id, or None if
    its job can never take it. Database errors go to the caller (the worker retries them)."""
    with sessions() as session:
        model_id = succeed(session, pending.job_id, pending.attempt, pending.registration, pending.worker)
        session.commit()
    return model_id


def waiting(data_dir: Path) -> list[Path]:
    return sorted((data_dir / FOLDER).glob("*.zip"))


def register_pending(sessions: sessionmaker[Session], data_dir: Path) -> int:
    """Register every kept model the database takes now; returns how many were registered. A file
    is removed once its model is registered, or once its job can never take it (cancelled, or
    ended by another attempt); it stays while the database is still out, and one that cannot be
    read is renamed ``.unreadable`` and logged."""
    registered = 0
    for path in waiting(data_dir):
        try:
            pending = read(path)
        except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
            # Not one this code wrote (or damaged): set aside for a person, never retried forever
            # nor allowed to stop the worker that finds it.
            path.rename(path.with_suffix(".unreadable"))
            log.error("kept model %s unreadable (%s); renamed .unreadable", path.name, type(exc).__name__)
            continue
        try:
            model_id = succeed_with(sessions, pending)
        except SQLAlchemyError as exc:
            log.warning(
                "kept model not registered yet: %s", type(exc).__name__, extra={"job_id": pending.job_id}
            )
            return registered  # the database is still out: the others would fail the same way
        extra = {"job_id": pending.job_id, "attempt": pending.attempt, "model_id": model_id}
        if model_id is None:
            log.warning("kept model dropped: its job was cancelled or ended by another attempt", extra=extra)
        else:
            log.info("kept model registered; job succeeded", extra=extra)
            registered += 1
        path.unlink()
    return registered
