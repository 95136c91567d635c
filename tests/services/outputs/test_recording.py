"""The MCAP recording, read back with mcap's own reader.

Every message is checked against Foxglove's published JSON schemas, vendored byte for byte in
tests/data/foxglove_schemas/ (its README says from where).
"""

from __future__ import annotations

import io
import json
from collections import Counter

import numpy as np
import torch
from mcap.reader import make_reader

from services.learning.episodes import episode_seeds, run_episodes
from services.learning.evaluation import held_out_targets
from services.learning.ppo import ActorCritic, PPOPolicy
from services.outputs.recording import STEP_S, write_recording
from services.robot.kinematics import TOOL_OFFSET_M, flange_pose
from services.spec import JobSpec
from services.task.camera import CameraPose
from tests.foxglove import (
    FOXGLOVE_SCHEMAS,
    VENDORED_BLOBS,
    assert_embedded_schemas_are_published,
    git_blob_id,
    invalid_messages,
    strict_json,
)


def _recording(n: int = 3):
    spec = JobSpec.model_validate({"dimension": 1, "sim": "kinematic", "max_steps": 6})
    torch.manual_seed(0)
    policy = PPOPolicy(ActorCritic(4, 1), spec.model_dump(mode="json"))
    episodes = run_episodes(policy, spec, held_out_targets(spec, n, 5), episode_seeds(5, n), keep_steps=n)
    camera = CameraPose.from_quaternion(spec.camera.position_m, spec.camera.quaternion_wxyz)
    return episodes, write_recording(episodes, camera, {"job_id": "abc"})


def test_recording_opens_with_foxglove_schemas_and_all_steps():
    episodes, data = _recording()
    reader = make_reader(io.BytesIO(data))
    summary = reader.get_summary()
    assert summary is not None
    schemas = {s.id: s for s in summary.schemas.values()}
    channels = {c.topic: c for c in summary.channels.values()}
    assert {t: schemas[c.schema_id].name for t, c in channels.items()} == {
        "/tf": "foxglove.FrameTransform",
        "/markers": "foxglove.SceneUpdate",
        "/handeye/step": "handeye.Step",
        "/handeye/episode": "handeye.Episode",
    }
    assert all(s.encoding == "jsonschema" for s in schemas.values())
    assert all(c.message_encoding == "json" for c in channels.values())
    assert {m.name: m.metadata for m in reader.iter_metadata()}["handeye"]["job_id"] == "abc"

    steps = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/handeye/step"])]
    assert len(steps) == sum(e["steps"] for e in episodes)
    first = episodes[0]["trace"][0]
    assert steps[0]["joints_rad"] == first["joints_rad"] and steps[0]["action"] == first["action"]
    assert steps[0]["reward"] == first["reward"] and steps[0]["ttd_m"] == first["ttd_m"]
    outcomes = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/handeye/episode"])]
    assert [o["success"] for o in outcomes] == [e["success"] for e in episodes]


def test_frame_transforms_follow_the_kinematics():
    episodes, data = _recording(1)
    reader = make_reader(io.BytesIO(data))
    tfs = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/tf"])]
    flange = [t for t in tfs if (t["parent_frame_id"], t["child_frame_id"]) == ("base", "flange")]
    tip = [t for t in tfs if (t["parent_frame_id"], t["child_frame_id"]) == ("flange", "tip")]
    assert len(flange) == episodes[0]["steps"] + 1 and len(tip) == 1
    last = flange[-1]
    T = flange_pose(episodes[0]["trace"][-1]["joints_rad"])
    np.testing.assert_allclose([last["translation"][k] for k in "xyz"], T[:3, 3], atol=1e-12)
    assert [tip[0]["translation"][k] for k in "xyz"] == TOOL_OFFSET_M.tolist()
    # The tip through the recorded transforms lands where the simulator put it.
    r = last["rotation"]
    R = CameraPose.from_quaternion((0, 0, 0), (r["w"], r["x"], r["y"], r["z"])).R_base_cam
    np.testing.assert_allclose(T[:3, 3] + R @ TOOL_OFFSET_M, episodes[0]["tip_base_m"], atol=1e-6)

    scenes = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/markers"])]
    ids = {e["id"] for s in scenes for e in s["entities"]}
    assert ids == {"target", "tip"}
    sphere = scenes[-1]["entities"][0]["spheres"][0]
    assert set(sphere) == {"pose", "size", "color"}


def test_vendored_schemas_are_upstreams_bytes():
    for name, blob in VENDORED_BLOBS.items():
        assert git_blob_id((FOXGLOVE_SCHEMAS / name).read_bytes()) == blob, name


def test_every_message_is_valid_against_foxglove_published_schemas():
    _, data = _recording()
    reader = make_reader(io.BytesIO(data))
    assert reader.get_header().library == "handeye-rl"
    invalid = invalid_messages(reader.iter_messages())
    counts: Counter[str] = Counter()
    log_times = []
    for schema, _, message in reader.iter_messages(log_time_order=False):  # as written
        assert schema is not None
        msg = strict_json(message.data)
        counts[schema.name] += 1
        # Foxglove's times: log_time in nanoseconds, the message's own {sec, nsec} stamps the same instant
        stamps = [msg["timestamp"]] if "timestamp" in msg else []
        stamps += [e["timestamp"] for e in msg.get("entities", [])]
        assert all(s["sec"] * 1_000_000_000 + s["nsec"] == message.log_time for s in stamps)
        assert message.publish_time == message.log_time
        log_times.append(message.log_time)
    assert not invalid, "\n".join(f"{n}x {e}" for e, n in sorted(invalid.items()))
    assert counts["foxglove.FrameTransform"] and counts["foxglove.SceneUpdate"]
    assert set(counts) == {
        "foxglove.FrameTransform",
        "foxglove.SceneUpdate",
        "handeye.Step",
        "handeye.Episode",
    }
    step_ns = round(STEP_S * 1e9)
    assert log_times == sorted(log_times) and {t % step_ns for t in log_times} == {0}
    assert sorted(set(log_times))[1] == step_ns  # 0.1 s apart, in ns: not seconds, not ms


def test_embedded_foxglove_schemas_are_the_published_ones():
    reader = make_reader(io.BytesIO(_recording(1)[1]))
    summary = reader.get_summary()
    assert summary is not None
    names = assert_embedded_schemas_are_published(summary.schemas.values())
    assert names == {"foxglove.FrameTransform", "foxglove.SceneUpdate"}
