"""``handeye drive --session FILE`` / ``--resume FILE`` (services/cell/session_file.py) over the
real app (FastAPI's TestClient) with the simulated cell: a session interrupted part-way (the robot
raising at its n-th move, as a Ctrl-C or a protective stop would, or the service lost at its n-th
call) goes on from its file without making its finished moves again, and ends as the session
that was never interrupted ends: the cell put back into its saved state (the camera's noise
stream and the arm's) sees the same samples, so the calibration is the same to the bit."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from handeye.cli import main
from services.cell.cells import VisionOptions
from services.cell.client import HandEyeClient, Sample, ServiceError
from services.cell.drive import drive
from services.cell.episode import Episode
from services.cell.planned import CalibrationGoal
from services.cell.scene import RenderSettings
from services.cell.session_file import SessionFile
from services.cell.simulated import SimulatedCell
from tests.conftest import exact_arm, register_untrained_model


@pytest.fixture
def settings(settings):
    return exact_arm(settings)  # the simulated cells' arms are the nominal UR10


def fail_at(monkeypatch, owner: type, name: str, call: int, error: BaseException) -> None:
    """``owner.name`` raising ``error`` at its ``call``-th call (counted from now), and working
    before it."""
    original = getattr(owner, name)
    calls = 0

    def failing(self, *args: Any, **kwargs: Any) -> Any:
        nonlocal calls
        calls += 1
        if calls == call:
            raise error
        return original(self, *args, **kwargs)

    monkeypatch.setattr(owner, name, failing)


def stored_samples(client, calibration_id: str) -> tuple[list[dict], np.ndarray]:
    record = client.get(f"/calibrations/{calibration_id}").json()
    return record["samples"], np.array(record["T_base_cam"])


# A planned calibration of 25 moves (this placement's goal takes more: the plan stops at max_moves).
PLANNED: dict[str, Any] = dict(camera_offset_deg=15.0, camera_offset_m=0.08, noise_mm=0.5, seed=4,
                               touches=0, progress=False, mode="calibrate",
                               goal=CalibrationGoal(0.06, 0.6, 25))  # fmt: skip


def test_a_planned_calibration_interrupted_at_move_20_takes_the_rest_and_ends_the_same(
    client, tmp_path: Path, monkeypatch
):
    """The floor of issue 32: a 25-move planned calibration (point camera at 0.5 mm) interrupted
    at move 20 and resumed takes <= 6 more moves and gives the calibration of an uninterrupted one
    with the same samples (T_base_cam to 1e-9)."""
    model_id = register_untrained_model(client.app.state.sessions, {"dimension": 3, "sim": "kinematic"})
    whole = drive("", model_id, client=HandEyeClient(http=client), **PLANNED)
    assert whole["moves"] == whole["calibration_moves"] == whole["n_samples"] == 25
    assert whole["resumed"] is False and whole["session_file"] is None

    path = tmp_path / "session.json"
    with monkeypatch.context() as m:
        fail_at(m, SimulatedCell, "movej", 21, KeyboardInterrupt())
        with pytest.raises(KeyboardInterrupt) as info:
            drive("", model_id, client=HandEyeClient(http=client), session=path, **PLANNED)
    assert f"kept in {path}: go on with it with --resume {path}" in info.value.__notes__[-1]
    kept = json.loads(path.read_text())
    assert kept["moves"] == 20 and kept["done"]["plan"]["moves"] == 20
    assert len(kept["done"]["plan"]["samples"]) == 20 and kept["done"]["calibration"] is None
    assert kept["interrupted"]["reason"].startswith("KeyboardInterrupt")

    resumed = drive("", model_id, client=HandEyeClient(http=client), resume=path, **PLANNED)
    assert resumed["resumed"] is True and resumed["session_file"] == str(path)
    assert resumed["moves_this_run"] == whole["moves"] - 20 <= 6
    assert resumed["moves"] == whole["moves"] and resumed["calibration_moves"] == whole["calibration_moves"]
    whole_samples, whole_T = stored_samples(client, whole["calibration_id"])
    resumed_samples, resumed_T = stored_samples(client, resumed["calibration_id"])
    assert resumed_samples == whole_samples  # the same 20 kept, the same 5 taken after the interruption
    np.testing.assert_allclose(resumed_T, whole_T, rtol=0, atol=1e-9)
    assert resumed["rotation_error_deg"] == pytest.approx(whole["rotation_error_deg"], abs=1e-9)
    finished = json.loads(path.read_text())
    assert finished["runs"] == 2 and finished["interrupted"] is None
    assert finished["done"]["report"]["calibration_id"] == resumed["calibration_id"]


EPISODES = ["--targets", "3", "--touches", "3", "--camera-offset-deg", "10", "--camera-offset-m", "0.05",
            "--noise-mm", "0.3", "--seed", "5", "--quiet"]  # fmt: skip


def test_drive_cli_keeps_an_episodes_session_and_goes_on_with_it_twice(client, tmp_path, monkeypatch, capsys):
    """Through ``handeye drive`` (its client on the app in this process): Ctrl-C in the second
    episode, then the service lost at the second touch, each a line naming the file to resume;
    a session file that exists or other arguments refused; the third run ends as the session
    that was never interrupted, its finished episodes and touches not made again."""
    model_id = register_untrained_model(client.app.state.sessions, {"dimension": 2, "sim": "kinematic"})
    monkeypatch.setattr("services.cell.drive.HandEyeClient", lambda url, key: HandEyeClient(http=client))
    argv = ["drive", "--api", "http://testserver", "--model", model_id, *EPISODES]

    def run(*extra: str) -> tuple[int, list[str], list[str]]:
        code = main([*argv, *extra])
        printed = capsys.readouterr()
        return code, printed.out.splitlines(), printed.err.splitlines()

    code, out, _ = run()
    assert code == 0
    whole = json.loads(out[-1])
    assert whole["moves"] > 30 and whole["touches_unreachable"] == 0

    path = tmp_path / "session.json"
    with monkeypatch.context() as m:
        fail_at(m, SimulatedCell, "movej", 30, KeyboardInterrupt())
        code, _, err = run("--session", str(path))
    assert code == 130 and len(err) == 1, err
    kept = json.loads(path.read_text())
    done_targets = len(kept["done"]["targets"])
    assert 1 <= done_targets <= 2 and kept["moves"] < 30  # the episode under way is driven again
    assert err[0] == (
        "handeye drive: interrupted (Ctrl-C); any move under way was stopped; the session so far "
        f"({kept['moves']} moves) is kept in {path}: go on with it with --resume {path}"
    )
    assert run("--session", str(path))[2] == [
        f"handeye drive: --session {path}: the file exists (a session kept before?): go on with it "
        f"with --resume {path}, or give another file"
    ]
    before = path.read_bytes()
    code, _, err = run("--seed", "6", "--noise-mm", "0.2", "--resume", str(path))
    assert code == 2 and len(err) == 1 and "not this session's arguments" in err[0], err
    assert "--seed (the session's 5, this run's 6); --noise-mm (the session's 0.3, this run's 0.2)" in err[0]
    assert path.read_bytes() == before  # a refusal leaves the session as it was

    with monkeypatch.context() as m:
        fail_at(m, HandEyeClient, "predict_transform", 2, ServiceError("GET /predict: cannot reach it"))
        code, _, err = run("--resume", str(path))
    assert code == 2 and len(err) == 1 and err[0].startswith("handeye drive: GET /predict: cannot reach it;")
    kept = json.loads(path.read_text())
    assert len(kept["done"]["targets"]) == 3 and len(kept["done"]["touches"]) == 1
    assert kept["interrupted"]["reason"] == "ServiceError: GET /predict: cannot reach it"

    code, out, _ = run("--resume", str(path))
    assert code == 0
    resumed = json.loads(out[-1])
    assert resumed["resumed"] is True and resumed["session_file"] == str(path)
    assert resumed["moves_this_run"] == 2 * 2  # the last two touches: home, then the goal
    assert resumed["moves"] == whole["moves"] and resumed["episodes"] == whole["episodes"]
    assert resumed["n_samples"] == whole["n_samples"]
    for key in ("rotation_error_deg", "translation_error_mm", "touch_median_error_mm", "touch_max_error_mm"):
        assert resumed[key] == pytest.approx(whole[key], abs=1e-9), key
    assert json.loads(path.read_text())["runs"] == 3
    code, out, err = run("--resume", str(path))  # complete: its report again, nothing moved
    assert code == 0 and json.loads(out[-1])["moves_this_run"] == 0 and "is complete" in err[0]


REACH: dict[str, Any] = dict(camera_offset_deg=15.0, camera_offset_m=0.08, noise_mm=0.5, seed=4, targets=3,
                             progress=False, mode="reach", goal=CalibrationGoal(0.1, 1.0, 12))  # fmt: skip


def test_a_reach_session_goes_on_after_its_check_and_its_targets(client, tmp_path, monkeypatch):
    """--mode reach: the planned calibration and the first target kept when the service is lost
    at the second; the check of a stored calibration kept part-way when the arm stops in it."""
    model_id = register_untrained_model(
        client.app.state.sessions, {"dimension": 3, "sim": "kinematic", "tolerance_m": 0.005}
    )
    api = HandEyeClient(http=client)
    whole = drive("", model_id, client=api, **REACH)
    path = tmp_path / "reach.json"
    with monkeypatch.context() as m:
        fail_at(m, HandEyeClient, "predict_transform", 2, ServiceError("GET /predict: connection lost"))
        with pytest.raises(ServiceError):
            drive("", model_id, client=api, session=path, **REACH)
    kept = json.loads(path.read_text())["done"]
    assert (
        kept["calibration"]["calibration_moves"] == whole["calibration_moves"] and len(kept["targets"]) == 1
    )
    resumed = drive("", model_id, client=api, resume=path, **REACH)
    assert resumed["calibration_id"] == kept["calibration"]["calibration_id"]  # not calibrated again
    assert resumed["moves_this_run"] == sum(r["steps"] for r in resumed["episodes"][1:])
    assert resumed["episodes"] == whole["episodes"] and resumed["moves"] == whole["moves"]

    checked = REACH | {"calibration_id": whole["calibration_id"]}
    again = drive("", model_id, client=api, **checked)
    path = tmp_path / "check.json"
    with monkeypatch.context() as m:
        fail_at(m, SimulatedCell, "movej", 2, KeyboardInterrupt())
        with pytest.raises(KeyboardInterrupt):
            drive("", model_id, client=api, session=path, **checked)
    kept = json.loads(path.read_text())["done"]
    assert len(kept["check_samples"]) == 1 and kept["check"] is None
    resumed = drive("", model_id, client=api, resume=path, **checked)
    assert resumed["check"] == again["check"] and resumed["check"]["check_moves"] == 3
    assert resumed["moves_this_run"] == 2 + 3 and resumed["moves"] == again["moves"]
    assert resumed["episodes"] == again["episodes"]


def test_a_marker_session_keeps_its_pivot(client, tmp_path, monkeypatch):
    """The rendered cell: the pivot's tip offsets kept once found (its 10 moves), so a session
    stopped in its first episode goes on with them and pivots no more."""
    model_id = register_untrained_model(
        client.app.state.sessions, {"dimension": 3, "sim": "kinematic", "tolerance_m": 0.005}
    )
    render = RenderSettings(width=800, height=600, fovy_deg=50.0, distortion=(-0.08, 0.02, 0.0, 0.0, 0.0))
    common: dict[str, Any] = dict(targets=2, seed=1, touches=0, progress=False, camera="rendered",
                                  vision=VisionOptions(frames=2, render=render))  # fmt: skip
    path = tmp_path / "pixels.json"
    with monkeypatch.context() as m:
        fail_at(m, SimulatedCell, "movej", 13, KeyboardInterrupt())
        with pytest.raises(KeyboardInterrupt):
            drive("", model_id, client=HandEyeClient(http=client), session=path, **common)
    kept = json.loads(path.read_text())
    assert kept["moves"] == 10 and kept["done"]["targets"] == []
    tip = kept["done"]["tip_offsets"]
    assert tip["report"]["tip_offset_source"] == "pivot" and tip["report"]["tip_offset_moves"] == 10
    assert all(marker["offset_sigma_m"] != [0.0, 0.0, 0.0] for marker in tip["setup"]["tool"])
    resumed = drive("", model_id, client=HandEyeClient(http=client), resume=path, **common)
    assert resumed["tip_offset_error_mm"] == tip["report"]["tip_offset_error_mm"]
    assert resumed["moves_this_run"] == sum(1 + e["steps"] for e in resumed["episodes"])  # home, the steps
    assert resumed["moves"] == 10 + resumed["moves_this_run"]
    assert resumed["calibration_weighted"] is True, resumed["calibration_error"]


def test_a_session_file_reads_back_what_it_kept_and_refuses_what_is_not_one(tmp_path):
    """Every field of the progress round-trips exactly (floats as JSON writes them); the file is
    replaced whole (no temporary left beside it); a file that is not a session is one line."""
    path = tmp_path / "kept.json"
    arguments = {"model": "m", "mode": "calibrate", "markers": Path("markers.yaml"), "lens": (-0.08, 0.02)}
    store = SessionFile.start(path, arguments, "http://a")
    rng = np.random.default_rng(0)
    weighted = Sample(rng.normal(size=3), rng.normal(size=6), np.diag(rng.uniform(0.1, 1, 3)))
    plain = Sample(rng.normal(size=3), rng.normal(size=6))
    episode = Episode(
        [weighted, weighted], 1, True, [2.5, 1.25], None, "tip not seen", [(0.1, 0.2, 0.3, 0.4)], "w"
    )
    done = store.progress
    done.targets.append((episode, {"steps": 1, "error_mm": 0.1 + 0.2}))
    done.check_samples.append(plain)
    done.plan.samples += [plain, plain]
    done.plan.unseen_joints_rad.append(rng.normal(size=6))
    done.plan.moves = 3
    done.touches.append({"unseen": False, "unreachable": True, "error_mm": None, "seen_mm": None})
    done.saved()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept.json"]

    back = SessionFile.resume(path, arguments, "http://b").progress
    ((episode_back, row_back),) = back.targets
    assert row_back == {"steps": 1, "error_mm": 0.1 + 0.2} and episode_back.noise_mm == episode.noise_mm
    assert (episode_back.moves, episode_back.done, episode_back.unseen) == (1, True, "tip not seen")
    read_back = [*episode_back.samples[:1], *back.check_samples, *back.plan.samples]
    for kept, read in zip([weighted, plain, plain, plain], read_back, strict=True):
        assert np.array_equal(kept.tip_cam_m, read.tip_cam_m)
        assert np.array_equal(kept.joints_rad, read.joints_rad)
        assert (kept.tip_cov_cam_mm2 is None) == (read.tip_cov_cam_mm2 is None)
    cov_back, cov = episode_back.samples[0].tip_cov_cam_mm2, weighted.tip_cov_cam_mm2
    assert cov_back is not None and cov is not None and np.array_equal(cov_back, cov)
    assert np.array_equal(back.plan.unseen_joints_rad[0], done.plan.unseen_joints_rad[0])
    assert back.plan.moves == 3
    assert back.touches == done.touches and back.calibration is None and back.report is None

    with pytest.raises(
        ValueError, match=r"--resume .*: --lens \(the session's \[-0.08, 0.02\], this run's \[0.0\]\)"
    ):
        SessionFile.resume(path, arguments | {"lens": (0.0,)}, "http://a")
    path.write_text('{"format": "something else"}')
    with pytest.raises(ValueError, match="not a handeye drive session file"):
        SessionFile.resume(path, arguments, "http://a")
    path.write_text("{half a")
    with pytest.raises(ValueError, match="not a handeye drive session file"):
        SessionFile.resume(path, arguments, "http://a")
    with pytest.raises(ValueError, match="no such file"):
        SessionFile.resume(tmp_path / "none.json", arguments, "http://a")
