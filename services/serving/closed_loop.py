"""One closed-loop step for a robot outside the service: what its camera and controller measured
now in, the next joint goals out.

A real cell does not know where its camera is, and neither does the policy: it sees only the
target-minus-tip error in the camera frame. So one step needs nothing but what the cell measures
(the target and the needle tip as its camera sees them, the controller's joints) and the previous
action of the episode. The observation and the move are built exactly as the environment builds
them (:func:`services.task.env.observation`, the spec's action function, the IK seeded with the
current joints), so a policy behaves identically in the simulator and on the robot; the endpoint
is stateless and the client carries ``prev_action`` from one answer to the next.

When to stop (``done``). The camera sees each point with Gaussian noise, of covariance
``Sigma`` (camera frame, mm^2): ``target_cov_cam_mm2`` / ``tip_cov_cam_mm2`` when the cell sends
them, else ``sigma^2 I`` with ``sigma`` the scalar ``camera_noise_mm`` (or the model's training
noise). The seen error ``e = target - tip`` is then the true error plus a noise ``n`` of covariance
``S = Sigma_target + Sigma_tip`` (two independent sightings). ``done`` must be wrong (the true
distance beyond the tolerance) in at most ``1 - DONE_CONFIDENCE`` of the checks, whatever the true
error is; ``z`` is the one-sided normal quantile of ``DONE_CONFIDENCE``.

Take a true error at distance ``r >= tolerance`` in direction ``a``. Its seen length along ``a``,
``a.e = r + a.n``, is normal with std ``sigma_a = sqrt(a^T S a)``, and the noise across ``a`` only
lengthens the seen distance (``|e| >= a.e``). So a rule that says done only when
``a.e <= tolerance - z sigma_a`` is wrong with probability ``P(a.n <= tolerance - r - z sigma_a) <=
1 - DONE_CONFIDENCE``: near the tolerance it is the noise along the error that matters. The true
direction is unknown, so this must hold for every ``a`` at once: done when ``max_a (a.e + z
sigma_a) <= tolerance``. That maximum is the farthest point from the origin of the ellipsoid
``e + {v : v^T S^-1 v <= z^2}`` (``a.e + z sigma_a`` is the ellipsoid's support function), so

    done  <=>  the z-ellipsoid of S around the seen error lies inside the tolerance ball
          <=>  |e| <= done_threshold = tolerance - margin(e),   margin = farthest(e) - |e|.

With isotropic noise (``S = 2 sigma^2 I``, the scalar form) the ellipsoid is a ball and the margin is
``z sqrt(2) sigma`` in every direction: the rule is exactly ``|e| <= tolerance - z sqrt(2) sigma``.
With a covariance the margin is at least ``z sigma_u``, ``sigma_u = sqrt(u^T S u)`` the noise along
the seen error ``u = e / |e|`` (the farthest point lies at least ``z sigma_u`` beyond ``e`` along
``u``), exactly that when ``u`` is the noisiest axis, and more elsewhere: noise that is large along
one axis also turns the seen error. With 0.7 mm along the optical axis and 0.02 mm across on each
point and a 5 mm tolerance, a margin of ``z sigma_u`` alone says done for 10.6 % of the sightings of
a tip at the tolerance whose error points 15 to 20 deg out of the image plane (the depth noise that
cancels the error's depth leaves a seen error across the axis, where ``sigma_u`` is 0.03 mm); the
ellipsoid keeps every direction at 1 % (``tests/api/test_anisotropic_noise.py``). The smallest margin
of any seen error is ``z sqrt(lambda_max(S))`` (at e = 0, where the ellipsoid is centred): when it
is the whole tolerance no sighting with that noise can be done: refused when the scalar
``camera_noise_mm`` carries it (the camera's declared noise: every sighting would be the same),
answered not done, with the reason in ``noise_warning``, when a sighting's covariance does (the next
sighting, from nearer or seeing more of the markers, may be precise enough). A tip that lingers
just outside the tolerance for several steps gets the 1 % chance at each check.

With a stored calibration (``calibration_id``) the tip is known twice: as the camera sees it and
where the arm's joints put it, through the calibration (services/calibration/prior.py). The two,
weighed by their covariances, are the tip the seen error and ``done`` are judged by; near the
calibration's samples the joints know the tip's depth far better than the camera, so ``S`` is
then mostly the target's. The geometry of the rule is services/serving/done_rule.py.

Frames: ``_cam`` camera frame (OpenCV axes), ``_base`` the UR base frame; metres and radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TypedDict

import numpy as np

from services.calibration.prior import CONSISTENCY_QUANTILE, CalibratedCamera
from services.robot import kinematics
from services.robot.arms import Arm
from services.serving.done_rule import DONE_CONFIDENCE, DONE_Z, done_threshold_m, farthest_seen_distance_mm
from services.serving.loaded_model import LoadedModel
from services.task.env import clip_action, observation

# The answer warns when the noise sent is this many times the training noise, and this much more
# (mm): a policy reacts to the whole seen error, and noise well beyond what it saw in training
# makes its moves erratic even though done stays safe (it allows for the noise sent).
NOISE_WARNING_FACTOR = 1.5
NOISE_WARNING_MIN_EXCESS_MM = 0.1
# The tip may stand this far outside the trained box: the policy's goals are clipped to the box
# and the arm settles within 0.05 mm of them, so a tip farther out is a robot that is not where
# this model's episodes run (another tool, another model, or an arm moved by hand).
TIP_SLACK_M = 0.02
# The IK keeps the needle vertical; a tool tilted more than this was not put there by the policy.
MAX_TOOL_TILT_DEG = 2.0
# No policy step turns a joint this far (0.18 rad at most in 6,000 random measurements): a larger
# turn is an IK branch change or a wrist flip, which no cell should make between two sightings.
MAX_JOINT_STEP_RAD = 0.5


class StepRefused(ValueError):
    """The measurement describes a state the policy never saw, or a move that is not safe; the
    message says what is wrong with ``field`` and what is allowed."""

    def __init__(self, field: str, msg: str):
        super().__init__(msg)
        self.field = field


class ModelCannotStep(RuntimeError):
    """The model cannot drive a real robot step by step (its action function needs the simulator)."""


@dataclass(frozen=True)
class Measurement:
    """What the cell measured at rest, before the next move."""

    target_cam_m: np.ndarray
    tip_cam_m: np.ndarray
    joints_rad: np.ndarray
    prev_action: np.ndarray | None  # the previous answer's action; None at an episode's start
    tool_offset_m: np.ndarray | None = None  # None: the model's needle
    camera_noise_mm: float | None = None  # None: the noise the model was trained with
    # 3x3 covariances of each seen point (camera frame, mm^2, validated symmetric PSD by the API);
    # None: camera_noise_mm (or the training noise) on each axis of that point.
    target_cov_cam_mm2: np.ndarray | None = None
    tip_cov_cam_mm2: np.ndarray | None = None
    # The arm whose joints these are (services/serving/arm_choice.py); None: the model's.
    arm: Arm | None = None
    # A stored calibration of this camera (calibration_id): the tip is then also where the arm's
    # forward kinematics put it, through the calibration, and judged by both.
    calibration: CalibratedCamera | None = None


class Seen(TypedDict):
    """What a step saw and judged ``done`` by: the seen distance, the noise, the arm."""

    seen_distance_m: float
    tolerance_m: float
    done_threshold_m: float
    noise_along_error_mm: float
    done_margin_mm: float
    camera_noise_mm: float | None  # None: each point's covariance was sent instead
    training_noise_mm: float
    noise_warning: str | None
    tip_base_m: list[float]
    tool_offset_m: list[float]
    robot: str
    kinematics: str
    tip_judged_by: str
    tip_calibration_d2: float | None


@dataclass(frozen=True)
class _Judged:
    """How the tip was judged: ``by`` "camera" or "camera and calibration"; ``d2`` the sighting's
    squared Mahalanobis distance from the calibration's prediction (None without one)."""

    by: str
    d2: float | None
    warning: str | None


class Move(Seen):
    """One closed-loop step's answer (``/act``'s body, ``ActOut``, less the model id): the joint
    goals and whether the tip is done, with what the step saw."""

    done: bool
    joint_goals_rad: list[float]
    tip_goal_base_m: list[float]
    action: list[float]
    step_m: float


def next_move(loaded: LoadedModel, seen: Measurement) -> Move:
    """The policy's next move for what the cell measured; raises StepRefused (a field of the
    measurement is outside what the policy was trained on, or the move is not reachable) or
    ModelCannotStep."""
    spec = loaded.spec
    if spec.shaping.action == "static":
        raise ModelCannotStep(
            f"model {loaded.model_id} uses static action shaping (eq. 4), whose goals carry fresh "
            "exploration noise at every step: it cannot be stepped deterministically; use a model "
            "trained with adaptive or dass action shaping"
        )
    n_act = len(loaded.action_fn.free_axes)
    arm = seen.arm or loaded.spec.arm()
    tool_offset_m = _tool_offset(seen.tool_offset_m)
    # Nothing sent: the training camera's noise, its noisiest axis on every axis (a model trained
    # with depth noise never certifies done on the across-noise alone).
    noise_mm = spec.camera.along_noise_mm if seen.camera_noise_mm is None else seen.camera_noise_mm
    if seen.camera_noise_mm is None:
        noise_mm = max(noise_mm, spec.camera.noise_mm)
    noise = _SeenNoise.of(seen, noise_mm)
    joints_rad = _joints(seen.joints_rad, arm)
    prev_action = _prev_action(seen.prev_action, n_act)
    tip_base_m = _tip_base_m(loaded, joints_rad, tool_offset_m, arm)
    tip_cam_m, noise, judged = _tip_with_calibration(seen, noise, tip_base_m)
    uncertifiable = noise.check_can_be_done(spec.tolerance_m)
    e_cam_m = _seen_error_cam_m(loaded, seen.target_cam_m, tip_cam_m, tip_base_m)

    obs, seen_distance_m = observation(e_cam_m, prev_action, loaded.action_fn)
    threshold_m, sigma_along_mm, margin_mm = noise.done_threshold(spec.tolerance_m, e_cam_m)
    seen_part: Seen = {
        "seen_distance_m": seen_distance_m,
        "tolerance_m": spec.tolerance_m,
        "done_threshold_m": threshold_m,
        "noise_along_error_mm": sigma_along_mm,
        "done_margin_mm": margin_mm,
        "camera_noise_mm": noise.scalar_mm,
        "training_noise_mm": spec.camera.rms_noise_mm,
        "noise_warning": "; ".join(
            w for w in (judged.warning, uncertifiable, noise.warning(spec.camera.rms_noise_mm)) if w
        )
        or None,
        "tip_judged_by": judged.by,
        "tip_calibration_d2": judged.d2,
        "tip_base_m": tip_base_m.tolist(),
        "tool_offset_m": tool_offset_m.tolist(),
        "robot": arm.name,
        "kinematics": arm.calibration.source if arm.calibration is not None else "nominal DH",
    }
    if seen_distance_m <= threshold_m:  # stop: hold still where the tip is
        return Move(
            done=True,
            joint_goals_rad=joints_rad.tolist(),
            tip_goal_base_m=tip_base_m.tolist(),
            action=[0.0] * n_act,
            step_m=0.0,
            **seen_part,
        )
    action = clip_action(loaded.policy.act(obs[None])[0])
    tip_goal_base_m = loaded.action_fn.goal(action, tip_base_m, seen_distance_m, rng=None)
    field = "tool_offset_m" if seen.tool_offset_m is not None else "joints_rad"
    try:
        q_goal_rad = kinematics.ik(tip_goal_base_m, joints_rad, tool_offset_m=tool_offset_m, arm=arm)
    except kinematics.Unreachable as exc:
        raise StepRefused(field, f"the next tip goal cannot be reached from these joints: {exc}") from exc
    turn_rad = np.abs(q_goal_rad - joints_rad)
    if turn_rad.max() > MAX_JOINT_STEP_RAD:
        i = int(turn_rad.argmax())
        raise StepRefused(
            field,
            f"the next tip goal {np.round(tip_goal_base_m, 4).tolist()} m turns joint {i} "
            f"({kinematics.JOINT_NAMES[i]}) by {turn_rad[i]:.3f} rad, more than the "
            f"{MAX_JOINT_STEP_RAD} rad a policy step ever needs (an IK branch change or a wrist "
            "flip): start the episode at the model's home_joints_rad",
        )
    return Move(
        done=False,
        joint_goals_rad=q_goal_rad.tolist(),
        tip_goal_base_m=tip_goal_base_m.tolist(),
        action=action.tolist(),
        step_m=float(np.linalg.norm(tip_goal_base_m - tip_base_m)),
        **seen_part,
    )


@dataclass(frozen=True)
class _SeenNoise:
    """The noise of one step's seen error e = target - tip: each point's covariance (camera frame,
    mm^2) when the cell sent one, else the scalar ``noise_mm`` on each axis of that point."""

    noise_mm: float  # camera_noise_mm, or the model's training noise
    target_cov_mm2: np.ndarray | None
    tip_cov_mm2: np.ndarray | None

    @classmethod
    def of(cls, seen: Measurement, noise_mm: float) -> _SeenNoise:
        def symmetric(cov: np.ndarray | None) -> np.ndarray | None:  # the API allowed rounding asymmetry
            return None if cov is None else (np.asarray(cov, float) + np.asarray(cov, float).T) / 2

        return cls(noise_mm, symmetric(seen.target_cov_cam_mm2), symmetric(seen.tip_cov_cam_mm2))

    @property
    def anisotropic(self) -> bool:
        return self.target_cov_mm2 is not None or self.tip_cov_mm2 is not None

    @property
    def scalar_mm(self) -> float | None:
        """The scalar noise when some point uses it; None when both points sent a covariance."""
        return None if self.target_cov_mm2 is not None and self.tip_cov_mm2 is not None else self.noise_mm

    def point_mm2(self, cov_mm2: np.ndarray | None) -> np.ndarray:
        return self.noise_mm**2 * np.eye(3) if cov_mm2 is None else cov_mm2

    @property
    def S_mm2(self) -> np.ndarray:
        """The seen error's covariance: the two sightings' noises are independent."""
        return self.point_mm2(self.target_cov_mm2) + self.point_mm2(self.tip_cov_mm2)

    def check_can_be_done(self, tolerance_m: float) -> str | None:
        """When no seen error could ever be done (the margin is the whole tolerance): refuse
        (StepRefused) if the scalar ``camera_noise_mm`` carries most of that noise, a property
        of the camera the cell declared; if a sighting's covariance does, return why this
        sighting cannot certify done (the next one, nearer or seeing more markers, may), and the
        step is answered, not done. With covariances the smallest margin is the one at e = 0,
        z sqrt(lambda_max(S)), along the noisiest direction."""
        if not self.anisotropic:
            if done_threshold_m(tolerance_m, self.noise_mm) <= 0:
                raise StepRefused(
                    "camera_noise_mm",
                    f"with {self.noise_mm:g} mm of noise per axis the camera cannot tell that the tip is "
                    f"within the model's tolerance of {tolerance_m * 1000:g} mm ({DONE_CONFIDENCE:.0%} "
                    f"confidence needs noise below {tolerance_m * 1000 / (DONE_Z * math.sqrt(2)):.3g} mm); "
                    "average several sightings per point to lower it, or use a model with a larger tolerance",
                )
            return None
        lam, Q = np.linalg.eigh(self.S_mm2)
        sigma_mm = math.sqrt(max(float(lam[-1]), 0.0))
        margin_mm = DONE_Z * sigma_mm
        tolerance_mm = tolerance_m * 1000
        if tolerance_mm - margin_mm > 0:
            return None
        u = Q[:, -1]
        named = ((self.target_cov_mm2, "target_cov_cam_mm2"), (self.tip_cov_mm2, "tip_cov_cam_mm2"))
        shares_mm2 = [float(u @ self.point_mm2(cov) @ u) for cov, _ in named]
        fields = ["camera_noise_mm" if cov is None else name for cov, name in named]
        field = fields[int(np.argmax(shares_mm2))]
        why = (
            f"the seen error's noise is {sigma_mm:.3g} mm (1 sigma) along its noisiest direction, "
            f"{np.round(u, 3).tolist()} in the camera frame ({shares_mm2[0]:.3g} mm^2 of its variance "
            f"from the target, {shares_mm2[1]:.3g} mm^2 from the tip): done needs a "
            f"{DONE_CONFIDENCE:.0%} margin of {DONE_Z:.3f} x {sigma_mm:.3g} = {margin_mm:.3g} mm "
            f"along it, at least the model's tolerance of {tolerance_mm:g} mm"
        )
        remedy = (
            f"average more frames per sighting (a covariance falls with their number; below "
            f"{tolerance_mm / DONE_Z:.3g} mm along that direction is needed), or use a model with a "
            f"tolerance above {margin_mm:.3g} mm"
        )
        if field == "camera_noise_mm":
            raise StepRefused(field, f"{why}, so no sighting could ever be done; {remedy}")
        return f"this sighting cannot certify done: {why} ({field}); the step is answered, not done; {remedy}"

    def done_threshold(self, tolerance_m: float, e_cam_m: np.ndarray) -> tuple[float, float, float]:
        """(done_threshold_m, the noise along the seen error in mm, the margin in mm) for this
        seen error (module docstring). Without covariances: today's ``z sqrt(2) sigma`` exactly."""
        if not self.anisotropic:
            threshold_m = done_threshold_m(tolerance_m, self.noise_mm)
            return threshold_m, math.sqrt(2.0) * self.noise_mm, DONE_Z * math.sqrt(2.0) * self.noise_mm
        S_mm2 = self.S_mm2
        e_mm = np.asarray(e_cam_m, float) * 1000
        distance_mm = float(np.linalg.norm(e_mm))
        margin_mm = float(farthest_seen_distance_mm(e_mm, S_mm2)) - distance_mm
        if distance_mm > 0:
            u = e_mm / distance_mm
            sigma_along_mm = math.sqrt(max(float(u @ S_mm2 @ u), 0.0))
        else:  # no direction: the noisiest one, the one the margin at e = 0 is taken along
            sigma_along_mm = math.sqrt(max(float(np.linalg.eigvalsh(S_mm2)[-1]), 0.0))
        return tolerance_m - margin_mm / 1000, sigma_along_mm, margin_mm

    @property
    def sent_mm(self) -> float:
        """The noise the step was sent, as one number per axis and point: the scalar, or with
        covariances the RMS over both points' axes, sqrt(trace(S) / 6), the isotropic noise whose
        seen error has the same total variance (what a policy reacting to all of e feels)."""
        return math.sqrt(float(np.trace(self.S_mm2)) / 6.0) if self.anisotropic else self.noise_mm

    def warning(self, training_noise_mm: float) -> str | None:
        """A sentence when the noise sent is well beyond the training noise, else None."""
        sent_mm = self.sent_mm
        if sent_mm <= NOISE_WARNING_FACTOR * training_noise_mm or (
            sent_mm - training_noise_mm <= NOISE_WARNING_MIN_EXCESS_MM
        ):
            return None
        what = f"{sent_mm:.3g} mm per axis on each seen point" + (
            " (the RMS over the axes of both points' noise, from the covariances)" if self.anisotropic else ""
        )
        trained = (
            "beyond the noiseless camera (camera.noise_mm 0)"
            if training_noise_mm == 0
            else f"{sent_mm / training_noise_mm:.1f}x the {training_noise_mm:g} mm (camera.noise_mm, "
            "with depth_noise_mm its RMS over the axes)"
        )
        return (
            f"the camera noise sent, {what}, is {trained} this model was trained with: its policy "
            "never saw sightings this noisy and may wander or stop short of the target (done still "
            "allows for the noise sent); average more frames per sighting, or train a model at the "
            f"measured noise: POST /jobs with camera.noise_mm {sent_mm:.2g}"
        )


def _tip_with_calibration(
    seen: Measurement, noise: _SeenNoise, tip_base_m: np.ndarray
) -> tuple[np.ndarray, _SeenNoise, _Judged]:
    """The tip the step judges by: the camera's sighting, fused with where the arm puts it
    through the calibration when one was sent and the two agree (services/calibration/prior.py)."""
    if seen.calibration is None:
        return np.asarray(seen.tip_cam_m, float), noise, _Judged("camera", None, None)
    tip_cov_m2 = noise.point_mm2(noise.tip_cov_mm2) * 1e-6
    fused = seen.calibration.fuse(seen.tip_cam_m, tip_cov_m2, tip_base_m)
    if not fused.fused:
        warning = (
            f"the camera sees the tip {fused.d2:.1f} (squared Mahalanobis distance) from where the "
            f"calibration puts it, beyond the {CONSISTENCY_QUANTILE:.2%} bound of both noises: the "
            "camera has moved since that calibration, or the tool is not the calibration's; the tip "
            "is judged by the camera alone (check the calibration: POST /calibrations/{id}/check)"
        )
        return np.asarray(seen.tip_cam_m, float), noise, _Judged("camera", fused.d2, warning)
    noise = replace(noise, tip_cov_mm2=fused.cov_cam_m2 * 1e6)
    return fused.p_cam_m, noise, _Judged("camera and calibration", fused.d2, None)


def _tool_offset(tool_offset_m: np.ndarray | None) -> np.ndarray:
    if tool_offset_m is None:
        return kinematics.TOOL_OFFSET_M
    problem = kinematics.tool_offset_problem(tool_offset_m)
    if problem:
        raise StepRefused("tool_offset_m", problem)
    return np.asarray(tool_offset_m, float)


def _joints(joints_rad: np.ndarray, arm: Arm) -> np.ndarray:
    violation = kinematics.limit_violation(joints_rad, arm)
    if violation:
        raise StepRefused("joints_rad", violation)
    return np.asarray(joints_rad, float)


def _prev_action(prev_action: np.ndarray | None, n_act: int) -> np.ndarray:
    if prev_action is None:
        return np.zeros(n_act, dtype=np.float32)
    a = np.asarray(prev_action, float)
    if a.shape != (n_act,) or np.abs(a).max() > 1.0:
        raise StepRefused(
            "prev_action",
            f"expected the previous answer's action: {n_act} numbers in [-1, 1] for this model "
            f"(its target box spans {n_act} axes), or null at an episode's first step; got {len(a)}"
            + ("" if a.shape != (n_act,) else f" with |max| {np.abs(a).max():.3g}"),
        )
    return a.astype(np.float32)


def _tip_base_m(
    loaded: LoadedModel, joints_rad: np.ndarray, tool_offset_m: np.ndarray, arm: Arm
) -> np.ndarray:
    tip_base_m, R_base_tool = kinematics.fk(joints_rad, tool_offset_m, arm)
    tilt_deg = math.degrees(math.acos(max(-1.0, min(1.0, -R_base_tool[2, 2]))))
    if tilt_deg > MAX_TOOL_TILT_DEG:
        raise StepRefused(
            "joints_rad",
            f"the tool is tilted {tilt_deg:.1f} deg from pointing straight down; the policy moves a "
            f"vertical needle (at most {MAX_TOOL_TILT_DEG:g} deg): start the episode at the model's "
            "home_joints_rad",
        )
    below = loaded.box_lo_m - TIP_SLACK_M - tip_base_m
    above = tip_base_m - loaded.box_hi_m - TIP_SLACK_M
    for axis, name in enumerate("xyz"):
        if below[axis] > 0 or above[axis] > 0:
            raise StepRefused(
                "joints_rad",
                f"these joints put the tip at {np.round(tip_base_m, 4).tolist()} m (base frame), "
                f"{max(below[axis], above[axis]) * 1000:.1f} mm beyond the {TIP_SLACK_M * 1000:g} mm "
                f"margin of the model's target box on base {name} "
                f"([{loaded.box_lo_m[axis]:.4f}, {loaded.box_hi_m[axis]:.4f}] m): the policy only "
                "ever moved the tip inside it; start the episode at the model's home_joints_rad",
            )
    return tip_base_m


def _seen_error_cam_m(
    loaded: LoadedModel, target_cam_m: np.ndarray, tip_cam_m: np.ndarray, tip_base_m: np.ndarray
) -> np.ndarray:
    target = np.asarray(target_cam_m, float)
    tip = np.asarray(tip_cam_m, float)
    for field, p in (("target_cam_m", target), ("tip_cam_m", tip)):
        if p[2] <= 0:
            raise StepRefused(
                field,
                f"{field} has depth z = {p[2]:.4f} m: a point the camera sees lies in front of it "
                "(camera frame, OpenCV axes: x right, y down, z forward, metres)",
            )
    e_cam_m = target - tip
    # Distances are the same in every frame: a target inside the box is no farther from this tip
    # than the box's farthest corner (plus the margins of a noisy sighting and of the tip).
    farthest_corner_m = np.maximum(np.abs(tip_base_m - loaded.box_lo_m), np.abs(tip_base_m - loaded.box_hi_m))
    reach_m = float(np.linalg.norm(farthest_corner_m)) + 2 * TIP_SLACK_M
    distance_m = float(np.linalg.norm(e_cam_m))
    if distance_m > reach_m:
        raise StepRefused(
            "target_cam_m",
            f"the camera sees the target {distance_m:.3f} m from the tip; the policy was trained "
            f"on targets inside its box, at most {reach_m:.3f} m from this tip: move the target "
            "into the model's target box (or check the units: metres)",
        )
    return e_cam_m
