"""The paper's reward and action functions: static (3)/(4), adaptive (12)/(13), DASS (14)-(17).

Pure functions of the tip-target distance (TTD, metres). Tiers follow (14)/(15): tier 0 when
TTD > a, 1 when b < TTD <= a, 2 when c < TTD <= b, 3 otherwise, with thresholds (a, b, c).

Sign of the progress reward: the paper prints (12) as ``(TTD_current - TTD_previous) * k``, which
would pay the agent for moving *away* from the target. Its reported returns (about 7, at most 9,
for reaching the target) only fit progress being positive, so we use
``(TTD_previous - TTD_current) * k`` everywhere (docs/design.md section 2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.spec import Shaping


def tier(ttd_m: float, thresholds_m: tuple[float, float, float]) -> int:
    """Index 0..3 of the DASS tier that ``ttd_m`` falls into (0 = farthest)."""
    a, b, c = thresholds_m
    if ttd_m > a:
        return 0
    if ttd_m > b:
        return 1
    if ttd_m > c:
        return 2
    return 3


def tiers(ttd_m: np.ndarray, thresholds_m: tuple[float, float, float]) -> np.ndarray:
    """``tier`` for an array of TTDs: the number of thresholds each is within."""
    a, b, c = thresholds_m
    return (ttd_m <= a).astype(int) + (ttd_m <= b) + (ttd_m <= c)


def static_reward(ttd_m: float, tolerance_m: float, m: float, n: float) -> float:
    """Eq. (3): ``m`` while the tip is farther than the tolerance ``d``, ``n`` once within it."""
    return n if ttd_m <= tolerance_m else m


def progress_reward(ttd_prev_m: float, ttd_now_m: float, k: float) -> float:
    """Eq. (12) with the progress sign: positive when the tip got closer."""
    return (ttd_prev_m - ttd_now_m) * k


def dass_reward(
    ttd_prev_m: float,
    ttd_now_m: float,
    k: float,
    thresholds_m: tuple[float, float, float],
    gains: tuple[float, float, float, float],
) -> float:
    """Eq. (14)/(16): the progress reward amplified by the gain of the tier the tip is now in."""
    return progress_reward(ttd_prev_m, ttd_now_m, k) * gains[tier(ttd_now_m, thresholds_m)]


@dataclass(frozen=True)
class RewardFunction:
    """The reward of one transition, configured from a spec's shaping."""

    shaping: Shaping
    tolerance_m: float

    def __call__(self, ttd_prev_m: float, ttd_now_m: float) -> float:
        s = self.shaping
        if s.reward == "static":
            return static_reward(ttd_now_m, self.tolerance_m, s.static_reward.m, s.static_reward.n)
        if s.reward == "adaptive":
            return progress_reward(ttd_prev_m, ttd_now_m, s.k)
        return dass_reward(ttd_prev_m, ttd_now_m, s.k, s.thresholds_m, s.reward_gains)


class ActionFunction:
    """Maps the actor's output ``a`` in [-1, 1]^D to a tip goal in the base frame.

    ``free_axes`` are the base-frame axes the target box spans (1, 2 or 3 of them); the others stay
    at the box's fixed coordinate. Goals are clipped to the box: the box is the workspace the robot
    was placed for, so every goal stays reachable with the needle vertical (and on the fixed axes,
    where lo == hi, the clip is what pins the coordinate).
    """

    def __init__(
        self, shaping: Shaping, box_lo_m: np.ndarray, box_hi_m: np.ndarray, free_axes: tuple[int, ...]
    ):
        self.shaping = shaping
        self.box_lo_m, self.box_hi_m = np.asarray(box_lo_m, float), np.asarray(box_hi_m, float)
        self.free_axes = tuple(free_axes)
        self._centre_m = (self.box_lo_m + self.box_hi_m) / 2.0
        self._half_extent_m = (self.box_hi_m - self.box_lo_m) / 2.0
        # Scatters the D action components onto their base-frame axes (one matrix product a step).
        self._to_base = np.zeros((3, len(self.free_axes)))
        self._to_base[list(self.free_axes), range(len(self.free_axes))] = 1.0

    def scale_m(self, ttd_m: float) -> float:
        """Metres that one unit of action moves the tip at this TTD (used to scale observations)."""
        s = self.shaping
        if s.action == "static":
            return float(self._half_extent_m.max())
        if s.action == "adaptive":
            return s.lambda_m
        return s.action_gains_m[tier(ttd_m, s.thresholds_m)]

    def scale_batch_m(self, ttd_m: np.ndarray) -> np.ndarray:
        """``scale_m`` for an array of TTDs."""
        s = self.shaping
        if s.action != "dass":
            return np.full(len(ttd_m), self.scale_m(0.0))
        return np.asarray(s.action_gains_m)[tiers(ttd_m, s.thresholds_m)]

    def exploration_noise(self, rng: np.random.Generator | None) -> np.ndarray:
        """Eq. (4)'s noise for one static action: |N(0,1) * omega| clipped to 0.1, in action units."""
        if rng is None:
            raise ValueError("static action shaping (eq. 4) draws exploration noise: it needs an rng")
        return np.clip(rng.standard_normal(len(self.free_axes)) * self.shaping.static_noise, -0.1, 0.1)

    def goal(
        self, a: np.ndarray, p_tip_base_m: np.ndarray, ttd_m: float, rng: np.random.Generator | None
    ) -> np.ndarray:
        """Tip goal for action ``a``: eq. (4) (absolute, with exploration noise), (13) or (15)."""
        a = _unit_clip(np.asarray(a, dtype=float))
        if self.shaping.action == "static":
            noise = self.exploration_noise(rng)
            p_goal = self._centre_m + (self._to_base @ _unit_clip(a + noise)) * self._half_extent_m
        else:
            p_goal = p_tip_base_m + (self._to_base @ a) * self.scale_m(ttd_m)
        return np.minimum(np.maximum(p_goal, self.box_lo_m), self.box_hi_m)

    def goal_batch(
        self, a: np.ndarray, p_tip_base_m: np.ndarray, ttd_m: np.ndarray, noise: np.ndarray | None
    ) -> np.ndarray:
        """``goal`` for N actions (N, D) at once; static shaping takes each row's
        ``exploration_noise`` in ``noise`` (N, D)."""
        a = _unit_clip(np.asarray(a, dtype=float))
        if self.shaping.action == "static":
            assert noise is not None, "static action shaping (eq. 4) needs its exploration noise"
            p_goal = self._centre_m + (_unit_clip(a + noise) @ self._to_base.T) * self._half_extent_m
        else:
            p_goal = p_tip_base_m + (a @ self._to_base.T) * self.scale_batch_m(ttd_m)[:, None]
        return np.minimum(np.maximum(p_goal, self.box_lo_m), self.box_hi_m)


def _unit_clip(a: np.ndarray) -> np.ndarray:
    return np.minimum(np.maximum(a, -1.0), 1.0)
