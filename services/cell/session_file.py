"""``handeye drive --session FILE`` / ``--resume FILE``: a session kept in a local JSON file as it
goes, and continued from it after an interruption.

The file holds the arguments that define the session (``arguments``, by flag; a resume with any
other value is refused, naming the flag), the moves made, a simulated cell's hidden placement (as
drawn from ``--seed``, checked again on resume) and its state (the camera's random stream and the
arm's, :meth:`services.cell.simulated.SimulatedCell.state`), and the finished work
(:class:`~services.cell.progress.SessionProgress`: the pivot's tip offsets, the episodes or targets
with their rows, a check's samples and answer, the plan's samples and unseen poses, the stored
calibration, the touches, and the report once the session is complete).

It is written whole after every change of the progress (write to a temporary file beside it,
fsync, rename over it): the file is always one complete state, the last good one, whatever stops
the session. When the session fails, the reason is added to that same state (``interrupted``).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from services.cell.cells import VisionOptions
from services.cell.client import Sample
from services.cell.episode import Episode
from services.cell.planned import CalibrationGoal
from services.cell.progress import PlanState, SessionProgress

FORMAT = "handeye-drive-session"
VERSION = 1


class SessionFileError(RuntimeError):
    """The session file could not be written; the last good state stays in it."""


class SessionFile:
    """One session's file at ``path``: start one (:meth:`start`) or go on with one (:meth:`resume`);
    its ``progress`` is the session's, and every ``progress.saved()`` writes the file. ``snapshot``
    (set by the session once its cell is open) tells the moves made and the cell's state to save
    with it."""

    def __init__(self, path: Path, document: dict[str, Any], progress: SessionProgress):
        self.path = path
        self._document = document
        self.progress = progress
        progress.saved = self.save
        self.snapshot: Callable[[], tuple[int, dict[str, Any] | None]] | None = None

    @classmethod
    def start(cls, path: Path, arguments: dict[str, Any], api: str) -> SessionFile:
        """A new session's file, written at once (an unwritable path fails before anything moves).
        Refuses a file that exists: it may be an interrupted session's, which ``--resume`` goes on
        with."""
        if path.exists():
            raise ValueError(
                f"--session {path}: the file exists (a session kept before?): go on with it with "
                f"--resume {path}, or give another file"
            )
        document = {
            "format": FORMAT,
            "version": VERSION,
            "arguments": _plain(arguments),
            "api": api,
            "runs": 1,
            "moves": 0,
            "placement": None,
            "cell_state": None,
            "done": None,
            "interrupted": None,
        }
        session = cls(path, document, SessionProgress())
        session.save()
        return session

    @classmethod
    def resume(cls, path: Path, arguments: dict[str, Any], api: str) -> SessionFile:
        """The session kept in ``path``, to go on with: ValueError (one line) when the file is not
        one, or when ``arguments`` differ from the session's (every flag that differs named)."""
        document = _read(path)
        differ = [
            f"--{flag} (the session's {json.dumps(document['arguments'].get(flag))}, this run's "
            f"{json.dumps(value)})"
            for flag, value in _plain(arguments).items()
            if document["arguments"].get(flag) != value
        ]
        differ += [f"--{flag} (the session's {json.dumps(v)}, not given)"
                   for flag, v in document["arguments"].items() if flag not in arguments]  # fmt: skip
        if differ:
            raise ValueError(
                f"--resume {path}: not this session's arguments: {'; '.join(differ)}. Give the "
                "session's own (its command, with --resume in place of --session)"
            )
        try:
            progress = _progress(document["done"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"--resume {path}: its progress cannot be read ({exc!r})") from exc
        document |= {"api": api, "runs": document["runs"] + 1, "interrupted": None}
        return cls(path, document, progress)

    @property
    def moves(self) -> int:
        """The robot moves of the last good state."""
        return int(self._document["moves"])

    @property
    def cell_state(self) -> dict[str, Any] | None:
        """A simulated cell's state at the last good state (None: not saved yet, or a real cell)."""
        return self._document["cell_state"]

    def placement(self, rotation_deg: np.ndarray, shift_m: np.ndarray) -> None:
        """Keep the simulated camera's hidden placement; on resume, refuse one drawn otherwise
        (another version of the draw would put the camera elsewhere than the samples saw it)."""
        drawn = {"camera_rotation_deg": rotation_deg.tolist(), "camera_shift_m": shift_m.tolist()}
        kept = self._document["placement"]
        if kept is not None and kept != drawn:
            raise ValueError(
                f"--resume {self.path}: the camera placement drawn from --seed is {drawn}, the "
                f"session's was {kept}: this handeye draws placements otherwise, and cannot go on with it"
            )
        self._document["placement"] = drawn

    def save(self) -> None:
        """Write the session as it is now: the progress, and the moves and cell state of
        :attr:`snapshot`."""
        if self.snapshot is not None:
            moves, cell_state = self.snapshot()
            self._document |= {"moves": moves, "cell_state": cell_state}
        self._document["done"] = _progress_json(self.progress)
        self._write(self._document)

    def interrupted(self, exc: BaseException) -> None:
        """Add why the session stopped to its last good state (which stays as it was saved)."""
        reason = f"{type(exc).__name__}: {exc}".strip()
        self._write(self._document | {"interrupted": {"reason": reason, "at": time.strftime("%FT%T%z")}})

    def _write(self, document: dict[str, Any]) -> None:
        text = json.dumps(document | {"updated_at": time.strftime("%FT%T%z")}, indent=1, default=_scalar)
        temporary = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        try:
            with open(temporary, "w") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            os.replace(temporary, self.path)
        except OSError as exc:
            temporary.unlink(missing_ok=True)
            raise SessionFileError(
                f"the session file {self.path} cannot be written ({exc}); it keeps its last good state"
            ) from exc


def session_arguments(
    model_id: str,
    mode: str,
    camera: str,
    robot: str,
    seed: int,
    camera_offset_deg: float,
    camera_offset_m: float,
    noise_mm: float,
    touches: int,
    dry_run: bool,
    kinematics: dict[str, Any] | None,
    sim_arm_error: int | None,
    targets: int,
    samples: str,
    goal: CalibrationGoal,
    calibration_id: str | None,
    vision: VisionOptions,
) -> dict[str, Any]:
    """The arguments that define a ``handeye drive`` session, by flag (without its ``--``): those
    its mode and camera use. ``--api``, ``--api-key``, ``--quiet`` and ``--record`` may change on
    resume."""
    arguments: dict[str, Any] = {
        "model": model_id,
        "mode": mode,
        "camera": camera,
        "robot": robot,
        "seed": seed,
        "camera-offset-deg": camera_offset_deg,
        "camera-offset-m": camera_offset_m,
        "noise-mm": noise_mm,
        "touches": touches,
        "dry-run": dry_run,
        "kinematics": kinematics,
        "sim-arm-error": sim_arm_error,
    }
    if mode != "calibrate":
        arguments["targets"] = targets
    if mode == "episodes":
        arguments["samples"] = samples
    else:
        arguments |= {"sigma-deg": goal.sigma_deg, "sigma-mm": goal.sigma_mm, "max-moves": goal.max_moves}
    if mode == "reach":
        arguments["calibration-id"] = calibration_id
    if camera != "sim":  # a marker camera
        arguments |= {
            "markers": vision.markers,
            "intrinsics": vision.intrinsics,
            "tip-offset": vision.tip_offset,
            "frames": vision.frames,
            "depth": vision.depth,
        }
    if camera == "rendered":
        render = vision.render
        arguments |= {
            "image-size": f"{render.width}x{render.height}",
            "fov-deg": render.fovy_deg,
            "lens": list(render.distortion),
            "image-noise": render.image_noise,
        }
    return arguments


def _read(path: Path) -> dict[str, Any]:
    """The document in ``path``, checked to be a session file of this version."""
    try:
        document = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"--resume {path}: no such file") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ValueError(f"--resume {path}: not a handeye drive session file ({exc})") from None
    if not isinstance(document, dict) or document.get("format") != FORMAT:
        raise ValueError(f"--resume {path}: not a handeye drive session file (no format {FORMAT!r})")
    if document.get("version") != VERSION:
        raise ValueError(
            f"--resume {path}: a session file of version {document.get('version')!r}; this handeye "
            f"reads version {VERSION}"
        )
    return document


def _scalar(value: Any) -> Any:
    """numpy's numbers and arrays as JSON's."""
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON")


def _plain(value: Any) -> Any:
    """``value`` as it reads back from JSON (tuples as lists, paths as text), to compare."""
    return json.loads(json.dumps(value, default=_scalar))


def _sample(document: dict[str, Any]) -> Sample:
    cov = document.get("tip_cov_cam_mm2")
    return Sample(
        np.array(document["tip_cam_m"], float),
        np.array(document["joints_rad"], float),
        None if cov is None else np.array(cov, float),
    )


def _episode_json(episode: Episode) -> dict[str, Any]:
    return {
        "samples": [s.to_json() for s in episode.samples],
        "moves": episode.moves,
        "done": episode.done,
        "act_latency_ms": episode.act_latency_ms,
        "refused": episode.refused,
        "unseen": episode.unseen,
        "noise_mm": [list(n) for n in episode.noise_mm],
        "noise_warning": episode.noise_warning,
    }


def _episode(document: dict[str, Any]) -> Episode:
    return Episode(
        samples=[_sample(s) for s in document["samples"]],
        moves=int(document["moves"]),
        done=bool(document["done"]),
        act_latency_ms=[float(t) for t in document["act_latency_ms"]],
        refused=document["refused"],
        unseen=document["unseen"],
        noise_mm=[(a, b, c, d) for a, b, c, d in document["noise_mm"]],
        noise_warning=document["noise_warning"],
    )


def _progress_json(progress: SessionProgress) -> dict[str, Any]:
    plan = progress.plan
    return {
        "tip_offsets": None
        if progress.tip_setup is None
        else {"setup": progress.tip_setup, "report": progress.tip_report},
        "targets": [{"episode": _episode_json(e), "row": row} for e, row in progress.targets],
        "check_samples": [s.to_json() for s in progress.check_samples],
        "check": progress.check,
        "plan": {
            "samples": [s.to_json() for s in plan.samples],
            "unseen_joints_rad": [np.asarray(q, float).tolist() for q in plan.unseen_joints_rad],
            "moves": plan.moves,
        },
        "calibration": progress.calibration,
        "touches": progress.touches,
        "report": progress.report,
    }


def _progress(document: dict[str, Any] | None) -> SessionProgress:
    """The progress a file holds (None: a session that stopped before its first save)."""
    if document is None:
        return SessionProgress()
    tip = document["tip_offsets"]
    plan = document["plan"]
    return SessionProgress(
        tip_setup=None if tip is None else tip["setup"],
        tip_report=None if tip is None else tip["report"],
        targets=[(_episode(t["episode"]), t["row"]) for t in document["targets"]],
        check_samples=[_sample(s) for s in document["check_samples"]],
        check=document["check"],
        plan=PlanState(
            [_sample(s) for s in plan["samples"]],
            [np.array(q, float) for q in plan["unseen_joints_rad"]],
            int(plan["moves"]),
        ),
        calibration=document["calibration"],
        touches=list(document["touches"]),
        report=document["report"],
    )
