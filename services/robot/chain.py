"""An arm's kinematic chain as its controller knows it: six fixed joint origins, each followed by
the joint's turn about its own z axis, and the flange's fixed pose in the last joint's frame.

    T_base_flange(q) = O_1 Rz(q_1) O_2 Rz(q_2) ... O_6 Rz(q_6) F

Both calibration formats of a real UR land here exactly (services/robot/arm_calibration.py): the
controller's DH deltas, T_i = Rz(theta_i + dtheta_i) Tz(d_i + dd_i) Tx(a_i + da_i) Rx(alpha_i +
dalpha_i), give O_1 = Rz(dtheta_1), O_i = M_(i-1) Rz(dtheta_i) and F = M_6 with M_i = Tz Tx Rx
of joint i's calibrated d, a, alpha (Rz(q + dtheta) = Rz(dtheta) Rz(q)); the kinematics YAML of
ur_calibration/ur_description gives O_i = Trans(x, y, z) Rz(yaw) Ry(pitch) Rx(roll) per joint
and F = I (its wrist_3_link frame is the flange). The nominal DH is the chain with zero deltas,
so the MuJoCo model (services/robot/model.py) places its bodies at these O_i for any arm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike

Matrix4 = tuple[tuple[float, ...], ...]


def dh_transform(theta_rad: float, d_m: float, a_m: float, alpha_rad: float) -> np.ndarray:
    """Rz(theta) Tz(d) Tx(a) Rx(alpha), the standard DH link transform (4x4)."""
    ct, st = math.cos(theta_rad), math.sin(theta_rad)
    ca, sa = math.cos(alpha_rad), math.sin(alpha_rad)
    return np.array(
        [
            [ct, -st * ca, st * sa, a_m * ct],
            [st, ct * ca, -ct * sa, a_m * st],
            [0.0, sa, ca, d_m],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def rz(theta_rad: float) -> np.ndarray:
    return dh_transform(theta_rad, 0.0, 0.0, 0.0)


def _frozen(T: np.ndarray) -> Matrix4:
    return tuple(tuple(float(v) for v in row) for row in np.asarray(T, float))


@dataclass(frozen=True)
class JointChain:
    """The six joint origins O_i and the flange F (4x4 each, as tuples: the chain is part of an
    arm's identity, hashed and compared). ``source`` says where the numbers came from."""

    origins: tuple[Matrix4, ...]
    flange: Matrix4
    source: str = "nominal DH"

    @classmethod
    def from_matrices(cls, origins: ArrayLike, flange: ArrayLike, source: str) -> JointChain:
        return cls(
            tuple(_frozen(T) for T in np.asarray(origins, float)), _frozen(np.asarray(flange, float)), source
        )

    @classmethod
    def from_dh(
        cls,
        d_m: ArrayLike,
        a_m: ArrayLike,
        alpha_rad: ArrayLike,
        theta_offset_rad: ArrayLike = (0.0,) * 6,
        source: str = "nominal DH",
    ) -> JointChain:
        """The chain of a DH table whose joint zeros sit ``theta_offset_rad`` from the readings."""
        table = zip(*(np.asarray(v, float).tolist() for v in (d_m, a_m, alpha_rad)), strict=True)
        links = [dh_transform(0.0, d, a, alpha) for d, a, alpha in table]
        offsets = np.asarray(theta_offset_rad, float).tolist()
        origins = [rz(offsets[0])] + [links[i - 1] @ rz(offsets[i]) for i in range(1, 6)]
        return cls.from_matrices(origins, links[5], source)

    def origin_matrices(self) -> np.ndarray:
        """(6, 4, 4) numpy copy of the origins."""
        return self._origins.copy()

    # The tuples as arrays, made once: every forward kinematics and Newton step reads them.
    @cached_property
    def _origins(self) -> np.ndarray:
        return np.array(self.origins)

    @cached_property
    def _flange(self) -> np.ndarray:
        return np.array(self.flange)

    def flange_poses(self, q_rad: np.ndarray) -> np.ndarray:
        """T_base_flange (N, 4, 4) for joint vectors (N, 6): the chain's product, row by row."""
        q = np.asarray(q_rad, float)
        n = len(q)
        T = np.broadcast_to(np.eye(4), (n, 4, 4))
        c, s = np.cos(q), np.sin(q)
        for i in range(6):
            T = (T.reshape(-1, 4) @ self._origins[i]).reshape(n, 4, 4)  # one product for all rows
            # T @ rz(q_i): the turn mixes the first two columns only
            x, y = T[:, :, 0].copy(), T[:, :, 1].copy()
            T[:, :, 0] = x * c[:, i, None] + y * s[:, i, None]
            T[:, :, 1] = y * c[:, i, None] - x * s[:, i, None]
        return (T.reshape(-1, 4) @ self._flange).reshape(n, 4, 4)

    def jacobian(self, q_rad: ArrayLike, p_point_flange_m: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """(T_base_flange (4, 4), J (6, 6)) at one joint vector: J's rows are the linear velocity
        of the flange-frame point ``p_point_flange_m`` and the angular velocity of the flange, per
        unit speed of each joint (every joint turns about its frame's z)."""
        q = np.asarray(q_rad, float)
        axes, origins_m = [], []
        T = np.eye(4)
        for i in range(6):
            T = T @ self._origins[i]
            axes.append(T[:3, 2].copy())
            origins_m.append(T[:3, 3].copy())
            T = T @ rz(q[i])
        T = T @ self._flange
        p_m = T[:3, :3] @ np.asarray(p_point_flange_m, float) + T[:3, 3]
        J = np.zeros((6, 6))
        for i in range(6):
            J[:3, i] = np.cross(axes[i], p_m - origins_m[i])
            J[3:, i] = axes[i]
        return T, J
