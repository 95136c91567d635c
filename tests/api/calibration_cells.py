"""A synthetic cell for the ``/calibrations`` tests: a camera only the test knows, the samples a
client would record with it, and the helpers that post them and read the answer."""

from __future__ import annotations

import numpy as np

from services.robot import kinematics, workspace
from services.robot.arms import UR10, Arm
from services.spec import CameraSpec, JobSpec
from services.task.camera import CameraPose
from services.task.env import target_box

NOISE_M = 0.5e-3
BOX_LO_M, BOX_HI_M = target_box(JobSpec())
Q_HOME_RAD = workspace.home_joints_rad(3)


def true_camera(rotation_deg=(5, -3, 8), offset_m=(0.05, 0, -0.02)) -> CameraPose:
    """The client's camera: the default one turned and shifted, never told to the service."""
    return CameraSpec().pose().moved(rotation_deg, offset_m)


def cell_samples(
    camera: CameraPose,
    seed: int,
    n: int = 60,
    noise_m: float = NOISE_M,
    tool_offset_m=kinematics.TOOL_OFFSET_M,
    arm: Arm = UR10,
) -> list[dict]:
    """What a client records: joints from IK of random points of the 3-D box, and the camera's
    sighting of the tip there with Gaussian noise (per axis); ``arm`` is the cell's true arm."""
    rng = np.random.default_rng(seed)
    samples = []
    for p_base_m in rng.uniform(BOX_LO_M, BOX_HI_M, (n, 3)):
        q_rad = kinematics.ik(p_base_m, Q_HOME_RAD, tool_offset_m=tool_offset_m, arm=arm)
        tip_base_m = kinematics.fk(q_rad, tool_offset_m, arm)[0]
        tip_cam_m = camera.to_camera(tip_base_m) + rng.normal(0.0, noise_m, 3)
        samples.append({"tip_cam_m": tip_cam_m.tolist(), "joints_rad": q_rad.tolist()})
    return samples


def T_of(record: dict) -> np.ndarray:
    return np.asarray(record["T_base_cam"], float)


def post(client, samples, **extra):
    return client.post("/calibrations", json={"samples": samples, **extra})


def field_errors(r) -> dict[str, str]:
    assert r.status_code == 422, r.text
    return {e["field"]: e["msg"] for e in r.json()["detail"]}
