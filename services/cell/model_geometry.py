"""What a cell's loop needs to know of a model, from ``GET /models/{id}``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from services.cell.client import ServiceError
from services.task.camera import CameraPose


@dataclass(frozen=True)
class ModelGeometry:
    """What the loop needs from ``GET /models/{id}``."""

    home_joints_rad: np.ndarray
    box_lo_m: np.ndarray
    box_hi_m: np.ndarray
    max_steps: int
    tolerance_m: float
    nominal_camera: CameraPose
    # The spec's camera.randomise ({rotation_deg, position_m}) or None: the placements it trained on.
    camera_randomise: dict[str, float] | None
    robot: str = "ur10"  # the arm it was trained for
    kinematics: dict[str, Any] | None = None  # that arm's own, as its spec gave them (None: nominal DH)

    @classmethod
    def from_record(cls, model: dict[str, Any]) -> ModelGeometry:
        if model.get("home_joints_rad") is None:
            raise ServiceError(
                f"model {model.get('id')} has no home_joints_rad: this service version cannot "
                "step it (it needs GET /models/{id} with home_joints_rad and POST /models/{id}/act)"
            )
        box = model["target_box_base_m"]
        return cls(
            home_joints_rad=np.asarray(model["home_joints_rad"], float),
            box_lo_m=np.asarray(box["lo"], float),
            box_hi_m=np.asarray(box["hi"], float),
            max_steps=int(model["spec"]["max_steps"]),
            tolerance_m=float(model["spec"]["tolerance_m"]),
            nominal_camera=CameraPose.from_quaternion(**model["camera_pose_base"]),
            camera_randomise=(model["spec"].get("camera") or {}).get("randomise"),
            robot=model.get("robot", "ur10"),
            kinematics=model["spec"].get("kinematics"),
        )

    @property
    def box_centre_m(self) -> np.ndarray:
        return (self.box_lo_m + self.box_hi_m) / 2

    def draw_targets(self, n: int, seed: list[int]) -> np.ndarray:
        """``n`` targets (n, 3), base frame, uniform in the model's box, from their own stream."""
        return np.random.default_rng(seed).uniform(self.box_lo_m, self.box_hi_m, (n, 3))
