"""``handeye export --calibration ID`` over real HTTP, against the API started as a subprocess
(uvicorn): what it writes is the API's own export, for the optical frame and for the driver's root
frame, and a calibration the service does not have is one line. Marked ``slow``."""

from __future__ import annotations

import subprocess
import sys

import httpx
import pytest

from tests.api.calibration_cells import cell_samples, true_camera
from tests.conftest import REPO

NUMBERS = "0.0003,0.0148,0.0002,-0.5,0.5,-0.5,0.5"


def handeye(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "handeye", *argv], cwd=REPO, capture_output=True, text=True, timeout=120
    )


@pytest.mark.slow
def test_export_over_real_http_is_the_apis_export(make_service):
    service = make_service()
    service.start_api()
    url = service.base_url
    created = httpx.post(
        f"{url}/calibrations", json={"samples": cell_samples(true_camera(), seed=31)}, timeout=60
    )
    calibration_id = created.json()["id"]
    plain = handeye("export", "--api", url, "--calibration", calibration_id, "--format", "easy_handeye")
    assert plain.returncode == 0, plain.stderr
    assert plain.stdout == httpx.get(f"{url}/calibrations/{calibration_id}?format=easy_handeye").text
    rooted = handeye(
        "export", "--api", url, "--calibration", calibration_id, "--root-to-optical", NUMBERS,
        "--camera-root-frame", "camera_link",
    )  # fmt: skip
    assert rooted.returncode == 0, rooted.stderr
    query = f"format=ros2&camera_root_frame=camera_link&root_to_optical={NUMBERS}"
    assert rooted.stdout == httpx.get(f"{url}/calibrations/{calibration_id}?{query}").text
    assert rooted.stdout.rstrip().endswith("--frame-id base --child-frame-id camera_link")

    missing = handeye("export", "--api", url, "--calibration", "nope")
    assert missing.returncode == 2 and missing.stdout == ""
    said = "handeye: GET /calibrations/nope: HTTP 404: no calibration with id 'nope'"
    assert missing.stderr.startswith(said) and len(missing.stderr.strip().splitlines()) == 1
