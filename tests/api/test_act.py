"""``POST /models/{id}/act``: one closed-loop step from what a robot measured, through the real app
(real SQLite registry, the policy loaded from its stored weights).

The central promise: the endpoint builds the observation and the move exactly as the environment
does, so one simulated episode stepped through ``/act`` gives the environment's joint goals."""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest

from services.learning.learners import load_policy
from services.robot import kinematics
from services.robot.arm_calibration import chain_from_deltas, random_deltas
from services.robot.arms import UR10
from services.serving import closed_loop
from services.serving.done_rule import DONE_CONFIDENCE, done_threshold_m
from services.task.env import HandEyeEnv
from tests.conftest import register_untrained_model

SPEC_3D = {"dimension": 3, "sim": "physics", "eval_episodes": 10, "tolerance_m": 0.005}


@pytest.fixture
def model_3d(client) -> str:
    return register_untrained_model(client.app.state.sessions, SPEC_3D)


def _body(env: HandEyeEnv, prev_action, **extra) -> dict:
    """What a cell would measure in ``env``'s state: both points through the true camera."""
    return {
        "target_cam_m": env.camera.to_camera(env.target_m).tolist(),
        "tip_cam_m": env.camera.to_camera(env.sim.tip_base_m()).tolist(),
        "joints_rad": env.sim.joints_rad().tolist(),
        "prev_action": prev_action,
        "camera_noise_mm": 0.0,
        **extra,
    }


def _home_env(client, model_id: str, spec: dict, near_home_m=None):
    """The model's policy (from its stored weights) and an environment at the start of an
    episode: a random target, or one ``near_home_m`` from the home tip."""
    policy = load_policy(io.BytesIO(client.get(f"/models/{model_id}/weights").content))
    env = HandEyeEnv(spec)
    obs, _ = env.reset(seed=3)
    if near_home_m is not None:
        obs, _ = env.reset(seed=3, options={"target_base_m": env.sim.tip_base_m() + near_home_m})
    return env, policy, obs


@pytest.mark.parametrize(
    ("sim", "dimension"), [("physics", 3), ("kinematic", 3), ("physics", 2), ("physics", 1)]
)
def test_an_episode_through_act_gives_the_environments_joint_goals(client, sim, dimension):
    spec = {**SPEC_3D, "sim": sim, "dimension": dimension}
    model_id = register_untrained_model(client.app.state.sessions, spec)
    env, policy, obs = _home_env(client, model_id, spec)
    prev_action, steps = None, 0
    for _ in range(env.job.max_steps):
        steps += 1
        answer = client.post(f"/models/{model_id}/act", json=_body(env, prev_action))
        assert answer.status_code == 200, answer.text
        move = answer.json()
        action = policy.act(obs[None])[0]
        obs, _, terminated, truncated, info = env.step(action)
        # env.step commanded its joint goals to the servos (ctrl); /act must give the same goals.
        np.testing.assert_allclose(move["joint_goals_rad"], env.sim.data.ctrl, rtol=0, atol=1e-9)
        np.testing.assert_allclose(move["action"], np.clip(action, -1, 1), rtol=0, atol=1e-7)
        assert move["done"] is False and move["step_m"] > 0
        prev_action = move["action"]
        if terminated or truncated:
            break
    assert steps == env.job.max_steps  # an untrained policy: the whole episode was compared


def test_done_when_the_seen_tip_is_on_the_target(client, model_3d):
    env, _, _ = _home_env(client, model_3d, SPEC_3D, near_home_m=[0.001, 0.0, 0.0])
    move = client.post(f"/models/{model_3d}/act", json=_body(env, None)).json()
    assert move["done"] is True and move["step_m"] == 0.0
    assert move["joint_goals_rad"] == env.sim.joints_rad().tolist()  # hold still
    assert move["seen_distance_m"] == pytest.approx(0.001, abs=1e-9)


def test_done_allows_for_the_camera_noise(client, model_3d):
    env, _, _ = _home_env(client, model_3d, SPEC_3D, near_home_m=[0.004, 0.0, 0.0])  # inside 5 mm
    quiet = client.post(f"/models/{model_3d}/act", json=_body(env, None, camera_noise_mm=0.0)).json()
    noisy = client.post(f"/models/{model_3d}/act", json=_body(env, None, camera_noise_mm=0.5)).json()
    assert quiet["done"] is True and quiet["done_threshold_m"] == 0.005
    # At 0.5 mm per seen point, 4 mm seen could be 5.6 mm true more often than 1 % of the time.
    assert noisy["done"] is False and noisy["done_threshold_m"] == pytest.approx(done_threshold_m(0.005, 0.5))
    assert noisy["done_threshold_m"] == pytest.approx(0.005 - 2.3263 * math.sqrt(2) * 0.0005, abs=1e-6)
    assert DONE_CONFIDENCE == 0.99


def test_the_answer_says_the_noise_and_the_margin_done_allowed_for(client, model_3d):
    env, _, _ = _home_env(client, model_3d, SPEC_3D, near_home_m=[0.004, 0.0, 0.0])
    noisy = client.post(f"/models/{model_3d}/act", json=_body(env, None, camera_noise_mm=0.5)).json()
    assert noisy["noise_along_error_mm"] == pytest.approx(math.sqrt(2) * 0.5)
    assert noisy["done_margin_mm"] == pytest.approx((0.005 - noisy["done_threshold_m"]) * 1000, abs=1e-9)
    assert noisy["camera_noise_mm"] == 0.5 and noisy["training_noise_mm"] == 0.0
    # The model was trained with a noiseless camera: 0.5 mm is beyond it, and the answer says so.
    assert "noiseless camera" in noisy["noise_warning"] and "camera.noise_mm 0.5" in noisy["noise_warning"]
    quiet = client.post(f"/models/{model_3d}/act", json=_body(env, None, camera_noise_mm=0.0)).json()
    assert quiet["noise_warning"] is None and quiet["done_margin_mm"] == 0.0


@pytest.mark.parametrize("sigma_mm", [0.2, 0.5, 1.0])
def test_a_tip_truly_at_the_tolerance_is_seen_done_at_most_1_percent_of_checks(sigma_mm):
    """The rule's promise, on 200,000 noisy sightings of a tip exactly at the tolerance (5 mm) in
    random directions: done in at most 1 - DONE_CONFIDENCE of them; farther out, less often."""
    rng = np.random.default_rng(0)
    tol_m, sigma_m = 0.005, sigma_mm / 1000
    threshold_m = done_threshold_m(tol_m, sigma_mm)

    def done_rate(true_distance_m: float) -> float:
        direction = rng.normal(size=(200_000, 3))
        e_true = direction / np.linalg.norm(direction, axis=1, keepdims=True) * true_distance_m
        e_seen = e_true + rng.normal(0, sigma_m, e_true.shape) - rng.normal(0, sigma_m, e_true.shape)
        return float(np.mean(np.linalg.norm(e_seen, axis=1) <= threshold_m))

    at_tolerance = done_rate(tol_m)
    assert 0.0 < at_tolerance <= 1 - DONE_CONFIDENCE
    assert done_rate(tol_m + sigma_m) < at_tolerance / 3
    if threshold_m > 4 * math.sqrt(2) * sigma_m:  # room inside: a tip on the target is seen done
        assert done_rate(0.0) > 0.99


def test_the_model_record_says_where_episodes_start(client, model_3d):
    record = client.get(f"/models/{model_3d}").json()
    np.testing.assert_allclose(record["home_joints_rad"], HandEyeEnv(SPEC_3D).q_home_rad, atol=1e-12)


@pytest.mark.parametrize(
    ("change", "field", "words"),
    [
        ({"joints_rad": [0.0, 0.0, 4.0, 0.0, 0.0, 0.0]}, "joints_rad", "outside the UR10's limits"),
        ({"joints_rad": [0.0] * 5}, "joints_rad", ""),
        ({"target_cam_m": [0.0, float("nan"), 1.0]}, "target_cam_m", ""),
        ({"tip_cam_m": [0.0, 0.0, -1.0]}, "tip_cam_m", "in front of it"),
        ({"target_cam_m": [3.0, 0.0, 2.0]}, "target_cam_m", "trained on targets inside its box"),
        ({"prev_action": [0.1, 0.2]}, "prev_action", "3 numbers in [-1, 1]"),
        ({"prev_action": [0.1, 0.2, 1.5]}, "prev_action", "3 numbers in [-1, 1]"),
        ({"tool_offset_m": [0.0, 0.0, 150.0]}, "tool_offset_m", "unit"),
        ({"camera_noise_mm": 3.0}, "camera_noise_mm", "cannot tell"),
        ({"camera_noise_mm": -1.0}, "camera_noise_mm", ""),
        ({"velocity": 1.0}, "velocity", ""),
    ],
)
def test_bad_measurements_are_refused_naming_the_field(client, model_3d, change, field, words):
    env, _, _ = _home_env(client, model_3d, SPEC_3D)
    body = json.dumps(_body(env, None) | change)  # NaN as JavaScript's literal, which json reads
    r = client.post(f"/models/{model_3d}/act", content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    fields = [e["field"] for e in r.json()["detail"]]
    assert any(f == field or f.startswith(field + ".") for f in fields), fields
    assert words in r.json()["message"]


def test_a_tip_outside_the_trained_box_or_a_tilted_tool_is_refused(client, model_3d):
    env, _, _ = _home_env(client, model_3d, SPEC_3D)
    q_far = kinematics.ik(env.sim.tip_base_m() + [0.0, 0.0, 0.35], env.q_home_rad)  # 5 cm over the box
    r = client.post(f"/models/{model_3d}/act", json=_body(env, None, joints_rad=q_far.tolist()))
    assert r.status_code == 422 and "beyond the 20 mm margin" in r.json()["message"], r.text
    q_tilted = env.q_home_rad + [0.0, 0.0, 0.0, 0.2, 0.0, 0.0]  # wrist_1 turned 11 degrees
    r = client.post(f"/models/{model_3d}/act", json=_body(env, None, joints_rad=q_tilted.tolist()))
    assert r.status_code == 422 and "tilted 11.5 deg" in r.json()["message"], r.text


def test_a_move_that_turns_a_joint_too_far_is_refused(client, model_3d, monkeypatch):
    """A safety net that a policy step never reaches (0.18 rad at most when probed): lowered
    here so that the first move of an episode trips it, naming the joint."""
    env, _, _ = _home_env(client, model_3d, SPEC_3D)
    monkeypatch.setattr(closed_loop, "MAX_JOINT_STEP_RAD", 1e-4)
    r = client.post(f"/models/{model_3d}/act", json=_body(env, None))
    assert r.status_code == 422 and "more than the 0.0001 rad a policy step ever needs" in r.text, r.text
    assert r.json()["detail"][0]["field"] == "joints_rad"


def test_a_longer_tool_moves_the_tip_and_the_goals(client, model_3d):
    env, _, _ = _home_env(client, model_3d, SPEC_3D)
    needle = client.post(f"/models/{model_3d}/act", json=_body(env, None)).json()
    tool = [0.0, 0.0, 0.16]
    longer = client.post(f"/models/{model_3d}/act", json=_body(env, None, tool_offset_m=tool)).json()
    assert longer["tip_base_m"][2] == pytest.approx(needle["tip_base_m"][2] - 0.01, abs=1e-9)
    # The goals put the longer tool's tip on its own goal.
    tip_m, _ = kinematics.fk(longer["joint_goals_rad"], tool)
    np.testing.assert_allclose(tip_m, longer["tip_goal_base_m"], atol=1e-9)


def test_a_request_for_another_arm_is_refused_naming_both(client, model_3d):
    env, _, _ = _home_env(client, model_3d, SPEC_3D)
    r = client.post(f"/models/{model_3d}/act", json=_body(env, None, robot="ur10e"))
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "robot", r.text
    assert "trained for the UR10 " in r.text and "is for the UR10e " in r.text


def test_the_arms_own_kinematics_move_the_tip_and_the_goals(client, model_3d):
    env, _, _ = _home_env(client, model_3d, SPEC_3D)
    deltas = random_deltas(5)
    own = client.post(f"/models/{model_3d}/act", json=_body(env, None, kinematics={"deltas": deltas})).json()
    nominal = client.post(f"/models/{model_3d}/act", json=_body(env, None)).json()
    assert own["kinematics"] == "calibration.conf deltas" and nominal["kinematics"] == "nominal DH"
    arm = UR10.calibrated(chain_from_deltas(UR10, deltas))
    np.testing.assert_allclose(own["tip_base_m"], kinematics.fk(env.sim.joints_rad(), arm=arm)[0], atol=1e-12)
    assert 1e-4 < np.linalg.norm(np.subtract(own["tip_base_m"], nominal["tip_base_m"])) < 0.01
    # Its goals put the calibrated arm's tip on its goal, to a micrometre.
    tip_m, _ = kinematics.fk(own["joint_goals_rad"], arm=arm)
    np.testing.assert_allclose(tip_m, own["tip_goal_base_m"], atol=1e-6)


def test_unknown_model_is_404_and_static_action_shaping_is_409(client):
    env = HandEyeEnv(SPEC_3D)
    env.reset(seed=0)
    r = client.post(f"/models/{'0' * 32}/act", json=_body(env, None))
    assert r.status_code == 404
    static = {**SPEC_3D, "shaping": {"action": "static"}}
    model_id = register_untrained_model(client.app.state.sessions, static)
    r = client.post(f"/models/{model_id}/act", json=_body(env, None))
    assert r.status_code == 409 and "static action shaping" in r.json()["detail"]


def test_act_is_in_the_openapi_with_examples(client):
    schema = client.get("/openapi.json").json()
    op = schema["paths"]["/models/{model_id}/act"]["post"]
    assert {"200", "404", "409", "422"} <= set(op["responses"])
    components = schema["components"]["schemas"]
    assert components["ActIn"]["examples"] and components["ActOut"]["examples"]


@pytest.mark.parametrize("huge_m", [1e6, 1e300])
@pytest.mark.parametrize("field", ["tip_cam_m", "target_cam_m"])
def test_a_point_no_camera_sees_is_refused_on_its_own_field(client, model_3d, field, huge_m):
    """Issue 35, 6: a tip 1e6 m away was refused as the target's distance from it, on
    target_cam_m, and at 1e300 m the message said "inf m". Each point is bounded on its own."""
    env, _, _ = _home_env(client, model_3d, SPEC_3D)
    body = _body(env, None)
    body[field] = [0.0, 0.0, huge_m]
    r = client.post(f"/models/{model_3d}/act", json=body)
    assert r.status_code == 422, r.text
    assert [e["loc"] for e in r.json()["detail"]] == [["body", field, 2]], r.text
    assert "less than or equal to 100" in r.json()["message"] and "inf" not in r.text


def test_a_huge_tool_or_joint_is_reported_as_sent_never_as_inf(client, model_3d):
    env, _, _ = _home_env(client, model_3d, SPEC_3D)
    r = client.post(f"/models/{model_3d}/act", json=_body(env, None, tool_offset_m=[0.0, 0.0, 1e300]))
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "tool_offset_m", r.text
    assert "a tool tip 1e+300 m from the flange; at most 0.5 m" in r.text and "inf" not in r.text
    r = client.post(f"/models/{model_3d}/act", json=_body(env, None, joints_rad=[1e300] + [0.0] * 5))
    (error,) = r.json()["detail"]
    assert error["field"] == "joints_rad" and "joint 0 (shoulder_pan) is 1e+300 rad" in error["msg"]
    assert len(error["msg"]) < 200, error  # 1e300 with 4 decimals was 300 digits
