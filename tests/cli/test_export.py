"""``handeye export`` (handeye/export_command.py) on calibrations the real app stored: the same text
as the API's export, base -> the driver's root frame from a file, numbers or a RealSense's factory
extrinsics (a fake pyrealsense2), and every bad input one line. Over real HTTP:
tests/e2e/test_export.py."""

from __future__ import annotations

import json
import logging
import shlex
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from handeye.cli import main
from services.task.camera import R_from_quaternion
from tests.api.calibration_cells import T_of, cell_samples, post, true_camera
from tests.services.cell.test_realsense_frames import (
    R_DEPTH_COLOUR,
    T_DEPTH_COLOUR_M,
    break_pyrealsense2,
    fake_pyrealsense2,
    realsense_ros_chain,
)

NUMBERS = "0.0003,0.0148,0.0002,-0.5,0.5,-0.5,0.5"  # camera_link -> an optical frame, x y z qx qy qz qw


@pytest.fixture
def record(client, tmp_path: Path) -> tuple[dict, Path]:
    """A calibration the app stored, and its record saved as a client saves GET /calibrations/{id}."""
    record = client.get(
        f"/calibrations/{post(client, cell_samples(true_camera(), seed=21)).json()['id']}"
    ).json()
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(record))
    return record, path


@pytest.fixture
def loggers() -> Iterator[None]:
    """-v sets the project's loggers' levels: put them back for the tests after."""
    saved = {name: logging.getLogger(name).level for name in ("handeye", "services")}
    yield
    for name, level in saved.items():
        logging.getLogger(name).setLevel(level)


def exported(capsys, argv: list[str]) -> str:
    assert main(argv) == 0, capsys.readouterr().err
    return capsys.readouterr().out


def published(text: str) -> tuple[np.ndarray, str, str]:
    """static_transform_publisher's arguments as the transform and the two frames they publish."""
    args = shlex.split(text)
    named = dict(zip(args[::2], args[1::2], strict=True))
    x, y, z, qx, qy, qz, qw = (float(named[f"--{k}"]) for k in ("x", "y", "z", "qx", "qy", "qz", "qw"))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_from_quaternion([qw, qx, qy, qz]), (x, y, z)
    return T, named["--frame-id"], named["--child-frame-id"]


def test_export_writes_what_the_api_exports(client, record, capsys, tmp_path):
    rec, path = record
    api = f"/calibrations/{rec['id']}"
    assert exported(capsys, ["export", "--record", str(path)]) == client.get(f"{api}?format=ros2").text
    out = tmp_path / "cell.calib"
    exported(capsys, ["export", "--record", str(path), "--format", "easy_handeye", "--out", str(out)])
    assert out.read_text() == client.get(f"{api}?format=easy_handeye").text
    rooted = [
        "export",
        "--record",
        str(path),
        "--root-to-optical",
        NUMBERS,
        "--camera-root-frame",
        "camera_link",
    ]
    query = f"{api}?format=ros2&camera_root_frame=camera_link&root_to_optical={NUMBERS}"
    assert exported(capsys, rooted) == client.get(query).text
    usb = exported(capsys, ["export", "--record", str(path), "--tracking-base-frame", "camera"])
    assert published(usb)[1:] == ("base", "camera")  # a usb_cam's optical frame is its root: base -> it


def test_export_to_the_root_frame_a_file_names(record, capsys, tmp_path):
    rec, path = record
    driver = tmp_path / "driver.yaml"
    driver.write_text(
        "frame_id: camera_link\nchild_frame_id: camera_color_optical_frame\n"
        "translation: {x: 0.0003, y: 0.0148, z: 0.0002}\nrotation: {x: -0.5, y: 0.5, z: -0.5, w: 0.5}\n"
    )
    T_base_link, parent, child = published(
        exported(capsys, ["export", "--record", str(path), "--root-to-optical", str(driver)])
    )
    T_link_optical = np.eye(4)
    T_link_optical[:3, :3] = R_from_quaternion([0.5, -0.5, 0.5, -0.5])
    T_link_optical[:3, 3] = (0.0003, 0.0148, 0.0002)
    assert (parent, child) == ("base", "camera_link")
    assert np.abs(T_base_link @ T_link_optical - T_of(rec)).max() < 1e-9


def test_export_to_camera_link_from_a_realsenses_factory_extrinsics(
    record, capsys, caplog, monkeypatch, loggers
):
    rec, path = record
    rs = fake_pyrealsense2()
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    text = exported(capsys, ["-v", "export", "--record", str(path), "--realsense", "123456789012"])
    T_base_link, parent, child = published(text)
    assert (parent, child) == ("base", "camera_link")
    T_link_optical = realsense_ros_chain(R_DEPTH_COLOUR, T_DEPTH_COLOUR_M)
    assert np.abs(T_base_link @ T_link_optical - T_of(rec)).max() < 1e-6  # float32 extrinsics
    assert ("enable_device", ("123456789012",)) in rs.log
    steps = {(r.name, r.levelname) for r in caplog.records}
    assert ("services.cell.realsense_frames", "INFO") in steps and ("handeye.export", "INFO") in steps
    named = exported(
        capsys, ["export", "--record", str(path), "--realsense", "--camera-root-frame", "cam1_link"]
    )
    assert published(named)[2] == "cam1_link"  # realsense-ros started with camera_name:=cam1


def one_line(argv: list[str], capsys) -> str:
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert captured.out == "" and len(lines) == 1, captured.err
    return lines[0]


def test_a_missing_libusb_is_one_line_that_shows_pyrealsense2s_error(record, capsys, monkeypatch):
    break_pyrealsense2(monkeypatch)
    line = one_line(["export", "--record", str(record[1]), "--realsense"], capsys)
    assert (
        "pyrealsense2 is installed but does not load: libusb-1.0.so.0: cannot open shared object file" in line
    )
    assert "apt install libusb-1.0-0" in line and "udev rules" in line


def test_bad_input_is_one_line(record, capsys, tmp_path):
    path = str(record[1])
    driver = tmp_path / "driver.yaml"
    unit = "translation: [0, 0, 0]\nrotation: [0, 0, 0, 1]\n"
    cases = {
        "unknown key 'parent' (the keys are frame_id, child_frame_id, translation, rotation, matrix)": (
            "parent: camera_link\n" + unit
        ),
        "matrix is not rigid": "matrix: [[1, 0.2, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n",
        "is to 'camera_depth_optical_frame'": "child_frame_id: camera_depth_optical_frame\n" + unit,
    }
    for says, content in cases.items():
        driver.write_text(content)
        assert says in one_line(["export", "--record", path, "--root-to-optical", str(driver)], capsys)
    flags = {
        "--root-to-optical's rotation must be a unit quaternion": [
            "--root-to-optical",
            "0,0,0,0,0,0,3",
            "--camera-root-frame",
            "camera_link",
        ],
        "no camera root frame is named": ["--root-to-optical", NUMBERS],
        "--camera-root-frame needs the driver's transform": ["--camera-root-frame", "camera_link"],
        "--camera-root-frame: '/camera_link' is not a ROS frame name": [
            "--camera-root-frame",
            "/camera_link",
            "--realsense",
        ],
    }
    for says, argv in flags.items():
        assert says in one_line(["export", "--record", path, *argv], capsys)
    (tmp_path / "other.json").write_text('{"id": "x"}')
    assert "it has no position_m, quaternion_wxyz" in one_line(
        ["export", "--record", str(tmp_path / "other.json")], capsys
    )
