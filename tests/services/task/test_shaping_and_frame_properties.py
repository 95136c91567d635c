"""Properties of the shaping functions and the frame transforms, for any valid input hypothesis
finds: tiers are ordered, rewards have the sign of progress, goals never leave the box, and camera
transforms are rigid and invert each other."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from services.spec import Shaping
from services.task.camera import (
    CameraPose,
    R_from_quaternion,
    R_mujoco_from_opencv,
    look_at,
    quaternion_from_R,
)
from services.task.shaping import ActionFunction, RewardFunction, dass_reward, progress_reward, tier

# Bounded and without per-example deadlines: a loaded CI machine must not make a property flaky.
bounded = settings(max_examples=100, deadline=None)

# Distances on a micrometre grid up to 2 m: fine enough for any cell, and far from float underflow.
ttd = st.integers(0, 2_000_000).map(lambda um: um / 1e6)
metres = st.floats(-3.0, 3.0)
point = st.tuples(metres, metres, metres).map(np.array)
gain = st.floats(0.1, 1e3)


@st.composite
def thresholds(draw) -> tuple[float, float, float]:
    c = draw(st.floats(1e-3, 0.5))
    b = c * draw(st.floats(1.01, 4.0))
    return b * draw(st.floats(1.01, 4.0)), b, c


@st.composite
def shapings(draw) -> Shaping:
    """A valid spec's shaping: the DASS rule holds (reward gains grow, action gains shrink)."""
    reward_gains = tuple(sorted(draw(st.lists(gain, min_size=4, max_size=4))))
    action_gains = tuple(sorted(draw(st.lists(st.floats(1e-3, 1.0), min_size=4, max_size=4)), reverse=True))
    return Shaping(
        reward=draw(st.sampled_from(["static", "adaptive", "dass"])),
        action=draw(st.sampled_from(["static", "adaptive", "dass"])),
        thresholds_m=draw(thresholds()),
        reward_gains=reward_gains,
        action_gains_m=action_gains,
        k=draw(st.floats(1e-3, 1e3)),
        lambda_m=draw(st.floats(1e-3, 1.0)),
        static_noise=draw(st.floats(0.0, 1.0)),
    )


@st.composite
def boxes(draw) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    lo = draw(point)
    free = tuple(sorted(draw(st.sets(st.integers(0, 2), min_size=1, max_size=3))))
    size = np.array([draw(st.floats(0.01, 1.0)) if i in free else 0.0 for i in range(3)])
    return lo, lo + size, free


unit_quaternion = (
    st.tuples(*[st.floats(-1, 1)] * 4)
    .map(np.array)
    .filter(lambda q: np.linalg.norm(q) > 1e-2)
    .map(lambda q: q / np.linalg.norm(q))
)


# -- shaping ----------------------------------------------------------------------------------------


@bounded
@given(ttd, ttd, thresholds())
def test_tier_grows_as_the_tip_closes_in(a, b, t):
    near, far = min(a, b), max(a, b)
    assert 0 <= tier(far, t) <= tier(near, t) <= 3


@bounded
@given(ttd, ttd, st.floats(1e-3, 1e3))
def test_progress_reward_has_the_sign_of_progress_and_is_antisymmetric(prev, now, k):
    r = progress_reward(prev, now, k)
    assert np.sign(r) == np.sign(prev - now)
    assert r == -progress_reward(now, prev, k)


@bounded
@given(ttd, ttd, st.floats(1e-3, 1e3), shapings())
def test_dass_reward_is_progress_times_the_tiers_gain(prev, now, k, s):
    r = dass_reward(prev, now, k, s.thresholds_m, s.reward_gains)
    gain_now = s.reward_gains[tier(now, s.thresholds_m)]
    assert np.isclose(r, progress_reward(prev, now, k) * gain_now)
    assert np.sign(r) == np.sign(prev - now)


@bounded
@given(st.floats(1e-3, 0.2), ttd, shapings(), st.floats(1e-3, 0.1))
def test_dass_pays_an_equal_step_at_least_as_much_closer_in(step, start, s, tolerance):
    """The DASS rule: the same progress is worth no less nearer the target."""
    near, far = sorted([start, start + 0.5])
    reward = RewardFunction(s.model_copy(update={"reward": "dass"}), tolerance)
    closer, farther = reward(near + step, near), reward(far + step, far)
    assert farther > 0 and closer >= farther * (1 - 1e-9)  # (1e-9: near + step - near rounds)


@bounded
@given(ttd, ttd, shapings(), st.floats(1e-3, 0.1))
def test_static_reward_takes_only_its_two_values(prev, now, s, tolerance):
    r = RewardFunction(s.model_copy(update={"reward": "static"}), tolerance)(prev, now)
    assert r == (s.static_reward.n if now <= tolerance else s.static_reward.m)


@bounded
@given(
    shapings(),
    boxes(),
    st.lists(st.floats(-5, 5), min_size=3, max_size=3),
    point,
    ttd,
    st.integers(0, 2**32 - 1),
)
def test_goals_never_leave_the_box_and_fixed_axes_stay_fixed(s, box, a, p_tip, d, seed):
    lo, hi, free = box
    fn = ActionFunction(s, lo, hi, free)
    goal = fn.goal(np.array(a[: len(free)]), p_tip, d, np.random.default_rng(seed))
    assert np.all(goal >= lo) and np.all(goal <= hi)
    fixed = [i for i in range(3) if i not in free]
    assert np.array_equal(goal[fixed], lo[fixed])


@bounded
@given(shapings(), boxes(), ttd, ttd)
def test_dass_step_shrinks_as_the_tip_closes_in(s, box, a, b):
    fn = ActionFunction(s.model_copy(update={"action": "dass"}), *box)
    near, far = min(a, b), max(a, b)
    assert 0 < fn.scale_m(near) <= fn.scale_m(far)


# -- frames -----------------------------------------------------------------------------------------


@bounded
@given(unit_quaternion)
def test_rotations_are_proper_and_round_trip_through_quaternions(q):
    R = R_from_quaternion(q)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert np.isclose(np.linalg.det(R), 1.0)
    q2 = quaternion_from_R(R)
    assert q2[0] >= 0 and np.isclose(abs(np.dot(q, q2)), 1.0)  # the same rotation (q ~ -q)
    np.testing.assert_allclose(R_from_quaternion(q2), R, atol=1e-9)
    M = R_mujoco_from_opencv(R)
    np.testing.assert_allclose(M @ M.T, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(M[:, 0], R[:, 0])  # image x is shared; y and z flip
    np.testing.assert_allclose(M[:, 1:], -R[:, 1:])


@bounded
@given(point, unit_quaternion, point, point)
def test_camera_transforms_are_rigid_and_invert_each_other(position, q, p, r):
    camera = CameraPose.from_quaternion(position, q)
    np.testing.assert_allclose(camera.to_base(camera.to_camera(p)), p, atol=1e-9)
    np.testing.assert_allclose(camera.to_camera(camera.to_base(p)), p, atol=1e-9)
    assert np.isclose(
        np.linalg.norm(camera.to_camera(p) - camera.to_camera(r)), np.linalg.norm(p - r), atol=1e-9
    )
    np.testing.assert_allclose(camera.to_camera(position), 0.0, atol=1e-9)
    np.testing.assert_allclose((camera.T_base_cam @ np.append(camera.to_camera(p), 1.0))[:3], p, atol=1e-9)


@bounded
@given(point, point, st.floats(-180, 180))
def test_look_at_puts_the_target_on_the_optical_axis(eye, target, roll):
    d = target - eye
    # look_at needs a line of sight that is not vertical (the up vector fixes the image x axis).
    if np.linalg.norm(d) < 1e-2 or np.linalg.norm(np.cross(d / np.linalg.norm(d), [0, 0, 1])) < 1e-2:
        return
    camera = CameraPose(eye, look_at(eye, target, roll_deg=roll))
    seen = camera.to_camera(target)
    np.testing.assert_allclose(seen[:2], 0.0, atol=1e-9)
    assert np.isclose(seen[2], np.linalg.norm(d))
