"""Which markers a cell uses and what each one locates: the ``--markers`` file.

    dictionary: DICT_4X4_50            # any cv2.aruco DICT_* (ArUco, or AprilTag as DICT_APRILTAG_*)
    target:                            # one marker or a list: the target point from each
      - {id: 0, side_m: 0.06, offset_m: [0.1, 0.2, 0.0]}
      - {id: 2, side_m: 0.06, offset_m: [-0.1, 0.2, 0.0]}
    tool:                              # one marker or a list: the needle tip from each
      - {id: 1, side_m: 0.06, offset_m: [0.09, -0.07, -0.1]}

Several markers for one point keep it in sight when the arm hides one of them; each visible
one gives the point, and they are fused by their covariances (:mod:`services.vision.sighting`).
``side_m`` is the black square's side (what a ruler measures on the print, not the white margin).
``offset_m`` is the located point in that marker's frame (OpenCV's: origin at the square's
centre, x right, y up on the print, z out of its face): for the target marker where the target
point is (its centre by default), for the tool marker where the needle tip is (from a pivot
calibration, ``handeye vision tip-offset``, which writes a file ``--tip-offset`` reads, with the
offset's standard error per axis, ``offset_sigma_m``: an error of the offset is the same in every
sighting, so no averaging removes it, and the tip's covariance carries it).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from services.file_values import number
from services.vision.markers import MarkerError, dictionary
from services.yaml_errors import yaml_problem


def _numbers(values: Any) -> tuple[float, ...] | None:
    """``values`` as floats when it is a sequence of numbers, None when not."""
    if isinstance(values, str | bytes | dict) or not hasattr(values, "__iter__"):
        return None
    numbers = []
    for v in values:
        n = number(v)
        if n is None:
            return None
        numbers.append(n)
    return tuple(numbers)


@dataclass(frozen=True)
class MarkerSpec:
    """One marker: its id in the dictionary, the black square's side (m), the point it locates in
    its own frame (m) and that offset's standard error per axis (m, marker frame)."""

    id: int
    side_m: float
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    offset_sigma_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not (isinstance(self.id, int) and not isinstance(self.id, bool) and self.id >= 0):
            raise MarkerError(f"a marker id is an integer >= 0, got {self.id!r}")
        side_m = number(self.side_m)
        if not (side_m is not None and np.isfinite(side_m) and 0.005 <= side_m <= 1.0):
            raise MarkerError(f"side_m is the black square's side in metres, 0.005-1, got {self.side_m!r}")
        offset = _numbers(self.offset_m)
        if (
            offset is None
            or len(offset) != 3
            or not np.all(np.isfinite(offset))
            or np.linalg.norm(offset) > 1.0
        ):
            raise MarkerError(
                f"offset_m is a point (3 numbers, m, within 1 m of the marker), got {self.offset_m!r}"
            )
        sigma = _numbers(self.offset_sigma_m)
        if sigma is None or len(sigma) != 3 or not all(0.0 <= v <= 0.1 for v in sigma):  # also refuses NaN
            raise MarkerError(
                f"offset_sigma_m is the offset's standard error per axis (3 numbers, 0-0.1 m), "
                f"got {self.offset_sigma_m!r}"
            )
        object.__setattr__(self, "side_m", side_m)
        object.__setattr__(self, "offset_m", offset)
        object.__setattr__(self, "offset_sigma_m", sigma)

    @property
    def offset(self) -> np.ndarray:
        return np.array(self.offset_m)

    @property
    def offset_cov_m2(self) -> np.ndarray:
        """The offset's covariance (3, 3), m², in the marker's frame."""
        return np.diag(np.square(self.offset_sigma_m))


@dataclass(frozen=True)
class MarkerSetup:
    """The target's markers, the tool's markers and their dictionary."""

    target: tuple[MarkerSpec, ...]
    tool: tuple[MarkerSpec, ...]
    dictionary: str = "DICT_4X4_50"
    sides_m: dict[int, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        dictionary(self.dictionary)  # an unknown name raises, listing the known ones
        target, tool = tuple(self.target), tuple(self.tool)
        if not target or not tool:
            raise MarkerError("a marker setup needs at least one target marker and one tool marker")
        ids = [m.id for m in target + tool]
        duplicates = sorted({i for i in ids if ids.count(i) > 1})
        if duplicates:
            raise MarkerError(f"every marker needs its own id; {duplicates} appear more than once")
        object.__setattr__(self, "target", target)
        object.__setattr__(self, "tool", tool)
        object.__setattr__(self, "sides_m", {m.id: m.side_m for m in target + tool})

    def with_tip_offsets(
        self,
        tip_offsets_marker_m: dict[int, np.ndarray],
        tip_offset_sigmas_m: dict[int, np.ndarray] | None = None,
    ) -> MarkerSetup:
        """The same setup with the needle tip's offset in each tool marker's frame (by id), and
        its standard error per axis when known (a pivot calibration's)."""
        missing = sorted({m.id for m in self.tool} - set(tip_offsets_marker_m))
        if missing:
            raise MarkerError(
                f"no tip offset for tool marker(s) {missing}: calibrate them (handeye vision tip-offset)"
            )
        sigmas = tip_offset_sigmas_m or {}
        tool = tuple(
            replace(
                m,
                offset_m=tuple(np.asarray(tip_offsets_marker_m[m.id], float)),
                offset_sigma_m=tuple(np.asarray(sigmas.get(m.id, (0.0, 0.0, 0.0)), float)),
            )
            for m in self.tool
        )
        return replace(self, tool=tool)

    def to_dict(self) -> dict[str, Any]:
        def marker(m: MarkerSpec) -> dict[str, Any]:
            return asdict(m) | {"offset_m": list(m.offset_m), "offset_sigma_m": list(m.offset_sigma_m)}

        return {
            "dictionary": self.dictionary,
            "target": [marker(m) for m in self.target],
            "tool": [marker(m) for m in self.tool],
        }

    def save(self, path: str | Path) -> None:
        Path(path).write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))

    @classmethod
    def from_dict(cls, document: Any) -> MarkerSetup:
        if not isinstance(document, dict) or not {"target", "tool"} <= set(document):
            raise MarkerError(
                "a marker setup has a dictionary, and target and tool: each one marker "
                "{id, side_m, offset_m, offset_sigma_m (optional)} or a list of them"
            )

        def markers(role: str) -> tuple[MarkerSpec, ...]:
            value = document[role]
            if not isinstance(value, list):  # one marker, named as the file names it
                return (marker(role, value),)
            return tuple(marker(f"{role}[{i}]", entry) for i, entry in enumerate(value))

        def marker(where: str, entry: Any) -> MarkerSpec:
            try:
                return MarkerSpec(**entry)
            except TypeError as exc:  # a missing or unknown key, or not a mapping
                raise MarkerError(
                    f"{where}: a marker is {{id, side_m, offset_m, offset_sigma_m (optional)}}: {exc}"
                ) from exc
            except MarkerError as exc:  # which marker, as the file says it
                raise MarkerError(f"{where}: {exc}") from exc

        return cls(markers("target"), markers("tool"), document.get("dictionary", "DICT_4X4_50"))

    @classmethod
    def load(cls, path: str | Path) -> MarkerSetup:
        """YAML or JSON. Raises MarkerError naming the file."""
        path = Path(path)
        try:
            text = path.read_text()
            document = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
            return cls.from_dict(document)
        except OSError as exc:
            raise MarkerError(f"cannot read the marker setup {path}: {exc.strerror or exc}") from exc
        except yaml.YAMLError as exc:
            raise MarkerError(f"{path} is not YAML: {yaml_problem(exc)}") from exc
        except ValueError as exc:  # a MarkerError, or JSON that is not
            raise MarkerError(f"{path}: {exc}") from exc
