"""``handeye drive`` (services/cell/drive.py) over the real app (FastAPI's TestClient) with a
simulated cell: the dry run steps every episode and never moves, the calibration from the samples
and the touches through it, the key checked before anything is driven, the command's exit codes,
and a rate-limited session that waits instead of ending. Sessions kept in a file and resumed:
test_drive_session.py."""

from __future__ import annotations

import io

import pytest
from fastapi.testclient import TestClient

from api import rate_limits
from api.main import create_app
from handeye.cli import main
from services.cell.client import HandEyeClient, ServiceError
from services.cell.drive import drive
from tests.conftest import free_port, register_untrained_model
from tests.services.cell.fake_time import FakeTime


def test_drive_dry_run_steps_every_episode_and_never_moves(client):
    model_id = register_untrained_model(client.app.state.sessions, {"dimension": 2, "sim": "kinematic"})
    out = io.StringIO()
    report = drive(
        "",
        model_id,
        targets=2,
        camera_offset_deg=5.0,
        camera_offset_m=0.02,
        noise_mm=0.5,
        seed=3,
        touches=4,
        dry_run=True,
        progress=True,
        out=out,
        client=HandEyeClient(http=client),
    )
    assert report["dry_run"] is True and report["targets"] == 2 and len(report["episodes"]) == 2
    assert report["calibration_id"] is None and "dry run" in report["calibration_error"]
    assert report["touch_median_error_mm"] is None
    # The arm stayed home, so no episode was done and each took every allowed step.
    assert report["max_steps_taken"] == report["max_steps"] == 16 and report["done_fraction"] == 0.0
    assert report["act_calls"] == 32 and report["act_latency_ms_p50"] > 0
    printed = out.getvalue()
    assert printed.count("dry run: movej") == 2 * (1 + 16)  # home, then each step's goal
    assert "target 2/2" in printed
    for key in (
        "reached_fraction",
        "median_error_mm",
        "p95_error_mm",
        "max_error_mm",
        "mean_steps",
        "rotation_error_deg",
        "translation_error_mm",
        "rotation_sigma_deg",
        "translation_sigma_mm",
        "n_samples",
        "n_inliers",
        "camera_offset_deg",
        "camera_offset_m",
        "noise_mm",
        "seed",
    ):
        assert key in report, key


def test_drive_calibrates_from_the_samples_and_touches_through_the_calibration(client):
    """An untrained policy misses, but its settled poses spread over the box and a noiseless
    camera sees each one: the calibration is exact, and so are the touches through it."""
    model_id = register_untrained_model(client.app.state.sessions, {"dimension": 2, "sim": "kinematic"})
    report = drive(
        "",
        model_id,
        targets=3,
        camera_offset_deg=10.0,
        camera_offset_m=0.05,
        noise_mm=0.0,
        seed=5,
        touches=3,
        progress=False,
        client=HandEyeClient(http=client),
    )
    assert report["placement_inside_trained_range"] is False  # a fixed-camera model, a moved camera
    assert report["calibration_error"] is None and isinstance(report["calibration_id"], str)
    # "all": one sample per settled pose, home included, so one more than the moves each episode.
    assert report["n_samples"] == report["samples_sent"] == sum(e["steps"] + 1 for e in report["episodes"])
    assert report["rotation_error_deg"] < 1e-3 and report["translation_error_mm"] < 0.05, report
    assert report["touches_unreachable"] == 0 and report["touch_median_error_mm"] < 0.2, report
    final = drive(
        "",
        model_id,
        targets=3,
        camera_offset_deg=10.0,
        camera_offset_m=0.05,
        seed=5,
        touches=0,
        samples="final",
        progress=False,
        client=HandEyeClient(http=client),
    )
    assert final["n_samples"] == 3 and final["touch_median_error_mm"] is None
    assert [e["error_mm"] for e in final["episodes"]] == [e["error_mm"] for e in report["episodes"]]  # seeded


def test_drive_checks_the_key_before_it_drives(settings):
    keyed = settings.model_copy(update={"api_key": "sesame"})
    app = create_app(keyed)
    with TestClient(app) as c:
        model_id = register_untrained_model(app.state.sessions, {"dimension": 2, "sim": "kinematic"})
        out = io.StringIO()
        with pytest.raises(ServiceError, match="POST /calibrations: HTTP 401") as info:
            drive("", model_id, targets=2, out=out, client=HandEyeClient(http=c))
        assert info.value.status == 401 and "target 1" not in out.getvalue()  # no episode was run
        HandEyeClient(api_key="sesame", http=c).check_calibration_access()  # raises if refused
        assert c.get("/calibrations", headers={"X-API-Key": "sesame"}).json()["items"] == []  # nothing stored


def test_drive_cli_exits_2_with_one_line_for_service_and_argument_errors(capsys):
    url = f"http://127.0.0.1:{free_port()}"
    assert main(["drive", "--api", url, "--model", "m", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("handeye drive: GET /models/m: cannot reach") and url in err[0]

    assert main(["drive", "--api", url, "--model", "m", "--targets", "0"]) == 2
    assert capsys.readouterr().err.strip() == "handeye drive: targets must be at least 1, got 0"
    assert main(["drive", "--api", url, "--model", "m", "--noise-mm", "-1"]) == 2
    assert "noise_mm must be a finite number >= 0" in capsys.readouterr().err


def test_a_rate_limited_session_waits_as_told_and_goes_on(settings, monkeypatch):
    """Issue 32: a 429 used to end the session. One /act every 2 s (the limiter on a test clock,
    which the client's sleep moves on): every step after the first waits its Retry-After, says so
    on the session's stream, and the session ends as it would unlimited."""
    clock = FakeTime()
    monkeypatch.setattr(rate_limits, "time", clock)
    app = create_app(settings.model_copy(update={"predict_rate_per_s": 0.5}))
    with TestClient(app) as c:
        model_id = register_untrained_model(app.state.sessions, {"dimension": 2, "sim": "kinematic"})
        out = io.StringIO()
        api = HandEyeClient(http=c, sleep=clock.sleep, wall_clock_s=clock.time)
        report = drive("", model_id, targets=1, touches=0, dry_run=True, out=out, client=api)
    assert report["act_calls"] == report["max_steps"] == 16
    assert clock.slept_s == [2.0] * 15
    retries = [line for line in out.getvalue().splitlines() if "service busy" in line]
    assert (
        retries == [f"POST /models/{model_id}/act: service busy (429): retrying in 2 s, attempt 2 of 5"] * 15
    )
