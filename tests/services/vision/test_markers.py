"""Markers in rendered images: unbiased corners, points with honest covariances, frames averaged,
a hidden marker refused. The scene is the rendered cell's (services.cell.scene) at 800 x 600 with
a lens, rendered in this process (MuJoCo offscreen, MUJOCO_GL=egl); the truth is the scene's own
geometry projected through the renderer's exact intrinsics."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.cell.scene import (
    CameraRenderer,
    MarkerRig,
    RenderSettings,
    mujoco_camera_quaternion,
    rendered_model,
)
from services.robot import kinematics
from services.robot.sim import ArmSim
from services.spec import JobSpec
from services.task.env import home_joints_rad, target_box
from services.vision.markers import detect, object_corners_m
from services.vision.sighting import NotSeen, SightingSettings, sight

SPEC = JobSpec()
CAMERA = SPEC.camera.pose()
LO_M, HI_M = target_box(SPEC)
HOME_RAD = home_joints_rad(SPEC)
SETTINGS = RenderSettings(width=800, height=600, fovy_deg=40.0, distortion=(-0.08, 0.02, 0.0, 0.0, 0.0))


class Scene:
    """The rendered cell in this process: place the target, move the tip, take a frame."""

    def __init__(self) -> None:
        self.rig = MarkerRig.facing(CAMERA, (LO_M + HI_M) / 2)
        self.model = rendered_model(self.rig, SETTINGS)
        self.sim = ArmSim(self.model)
        self.sim.set_camera_pose(CAMERA.position_m, mujoco_camera_quaternion(CAMERA))
        self.renderer = CameraRenderer(self.model, SETTINGS)
        self.intrinsics = SETTINGS.intrinsics
        self.setup = self.rig.setup.with_tip_offsets(self.rig.tip_offsets_marker_m)
        self.target_base_m = np.zeros(3)

    def pose(self, target_base_m: np.ndarray, tip_base_m: np.ndarray) -> None:
        self.target_base_m = np.asarray(target_base_m, float)
        self.sim.set_target_marker(*self.rig.target_pose(self.target_base_m))
        self.sim.reset(kinematics.ik(tip_base_m, HOME_RAD))

    def frame(self, rng: np.random.Generator, noise: float = 2.0) -> np.ndarray:
        image = self.renderer.render(self.sim.data).astype(float)
        return np.clip(np.rint(image + rng.normal(0, noise, image.shape)), 0, 255).astype(np.uint8)

    def true_corners_px(self) -> dict[int, np.ndarray]:
        """Every marker's corners, projected from the scene's geometry (target plates and tool plates)."""
        corners = {}
        for m in self.rig.setup.target:
            points = [
                self.target_base_m + self.rig.R_base_target @ (c - m.offset)
                for c in object_corners_m(m.side_m)
            ]
            corners[m.id] = self.intrinsics.project([CAMERA.to_camera(p) for p in points])
        T = kinematics.flange_pose(self.sim.joints_rad())
        for m, p_flange in zip(self.rig.setup.tool, self.rig.p_flange_tool_plates_m, strict=True):
            points = [
                T[:3, :3] @ (p_flange + self.rig.R_flange_plate @ c) + T[:3, 3]
                for c in object_corners_m(m.side_m)
            ]
            corners[m.id] = self.intrinsics.project([CAMERA.to_camera(p) for p in points])
        return corners


@pytest.fixture(scope="module")
def scene() -> Scene:
    return Scene()


def near_target_states(n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Targets in the middle of the box, tips within 10 mm of them."""
    rng = np.random.default_rng(seed)
    centre, half = (LO_M + HI_M) / 2, (HI_M - LO_M) / 4
    states = []
    for _ in range(n):
        target = rng.uniform(centre - half, centre + half)
        direction = rng.normal(size=3)
        states.append((target, target + direction / np.linalg.norm(direction) * rng.uniform(0, 0.01)))
    return states


def test_corners_through_a_lens_are_unbiased_to_hundredths_of_a_pixel(scene):
    """OpenCV's own refinements put these corners 0.17 px (SUBPIX) to 0.70 px (CONTOUR) inside the
    square; the edge-line fit is within 0.1 px everywhere, and does not shrink the marker."""
    rng = np.random.default_rng(0)
    errors, outward = [], []
    for target, tip in near_target_states(6, seed=1):
        scene.pose(target, tip)
        found = detect(scene.frame(rng), scene.setup.dictionary, scene.intrinsics, scene.setup.sides_m)
        truth = scene.true_corners_px()
        assert set(found) == set(truth)  # all four markers seen
        for marker_id, observation in found.items():
            d = observation.corners_px - truth[marker_id]
            errors.append(np.linalg.norm(d, axis=1))
            radial = truth[marker_id] - truth[marker_id].mean(axis=0)
            outward.append(np.sum(d * radial, axis=1) / np.linalg.norm(radial, axis=1))
    errors_px, outward_px = np.concatenate(errors), np.concatenate(outward)
    assert np.median(errors_px) < 0.05 and errors_px.max() < 0.2, (np.median(errors_px), errors_px.max())
    assert abs(outward_px.mean()) < 0.02, outward_px.mean()


def test_a_sighting_gives_both_points_and_their_difference_to_a_millimetre(scene):
    rng = np.random.default_rng(2)
    seen_errors_mm = []
    for target, tip in near_target_states(4, seed=3):
        scene.pose(target, tip)
        s = sight([scene.frame(rng) for _ in range(3)], scene.setup, scene.intrinsics)
        true_target, true_tip = CAMERA.to_camera(target), CAMERA.to_camera(scene.sim.tip_base_m())
        assert np.linalg.norm(s.target.p_cam_m - true_target) < 2e-3
        assert np.linalg.norm(s.tip.p_cam_m - true_tip) < 2e-3
        seen_errors_mm.append(np.linalg.norm(s.seen_error_cam_m - (true_target - true_tip)) * 1e3)
        # A single camera sees depth worse than across the image, and says so for the target; the
        # tip sits 14 cm behind its plate, where the plate's tilt moves it across the image too.
        assert s.target.sigma_along_axis_mm > 3 * s.target.sigma_across_axis_mm
        for point in (s.target, s.tip):
            assert point.frames == 3 and point.frames_rejected == 0 and len(point.marker_ids) == 2
    assert np.median(seen_errors_mm) < 1.0, seen_errors_mm


def test_the_tips_covariance_carries_the_tip_offsets_own_error(scene):
    """A pivot's error is the same in every sighting: K frames cannot average it away."""
    rng = np.random.default_rng(6)
    target, tip = near_target_states(1, seed=7)[0]
    scene.pose(target, tip)
    frames = [scene.frame(rng) for _ in range(3)]
    sigma_m = np.array([3e-4, 2e-4, 1e-4])
    sigmas = {m.id: sigma_m for m in scene.setup.tool}
    setup = scene.setup.with_tip_offsets(scene.rig.tip_offsets_marker_m, sigmas)
    exact, uncertain = sight(frames, scene.setup, scene.intrinsics), sight(frames, setup, scene.intrinsics)
    np.testing.assert_allclose(uncertain.tip.p_cam_m, exact.tip.p_cam_m)
    np.testing.assert_allclose(uncertain.target.cov_cam_m2, exact.target.cov_cam_m2)
    added_m2 = uncertain.tip.cov_cam_m2 - exact.tip.cov_cam_m2
    # The offset's covariance turned into the camera frame: the same eigenvalues.
    np.testing.assert_allclose(np.sort(np.linalg.eigvalsh(added_m2)), np.sort(sigma_m**2), rtol=1e-3)


def test_a_marker_that_disagrees_with_its_plate_widens_the_points_covariance(scene):
    """A marker cut in part keeps straight edges of its own but disagrees with the plate's other
    marker, in every frame alike: the plate fit's misfit widens the point's covariance."""
    from dataclasses import replace

    from services.vision.plate import PlateView, fit_views
    from services.vision.sighting import CORNER_FLOOR_PX

    rng = np.random.default_rng(8)
    target, tip = near_target_states(1, seed=9)[0]
    scene.pose(target, tip)
    found = detect(scene.frame(rng), scene.setup.dictionary, scene.intrinsics, scene.setup.sides_m)
    floor_n = CORNER_FLOOR_PX / scene.intrinsics.fx
    specs = scene.setup.target

    def point_cov(observations):
        fit = fit_views([PlateView.of(observations, specs, floor_n=floor_n)], "pose")
        assert fit is not None
        return fit.point()[1]

    whole = point_cov([found[m.id] for m in specs])
    first = specs[0].id
    # One corner of one marker pulled 0.5 px inwards, as an occluder's edge would pull it.
    corners_n = found[first].corners_n.copy()
    inwards = corners_n.mean(axis=0) - corners_n[0]
    corners_n[0] += 0.5 / scene.intrinsics.fx * inwards / np.linalg.norm(inwards)
    cut = point_cov([replace(found[first], corners_n=corners_n), *(found[m.id] for m in specs[1:])])
    assert np.trace(cut) > 4 * np.trace(whole)


def test_a_frame_that_disagrees_with_the_others_is_dropped(scene):
    rng = np.random.default_rng(4)
    target, tip = near_target_states(1, seed=5)[0]
    scene.pose(target, tip)
    frames = [scene.frame(rng) for _ in range(4)]
    frames[2] = np.roll(frames[2], 4, axis=1)  # the whole image shifted by 4 px: a torn frame
    s = sight(frames, scene.setup, scene.intrinsics)
    assert s.target.frames_rejected == 1 and s.tip.frames_rejected == 1
    good = sight([frames[i] for i in (0, 1, 3)], scene.setup, scene.intrinsics)
    np.testing.assert_allclose(s.target.p_cam_m, good.target.p_cam_m, atol=1e-12)


def test_a_marker_out_of_view_raises_naming_it_and_the_frames(scene):
    rng = np.random.default_rng(6)
    target, tip = near_target_states(1, seed=7)[0]
    scene.pose(target + np.array([0.0, 0.0, 3.0]), tip)  # the target 3 m up: out of the image
    with pytest.raises(
        NotSeen, match=r"the target's markers \[0, 1\] .* were seen in 0 of 2 frames; at least 2"
    ):
        sight([scene.frame(rng) for _ in range(2)], scene.setup, scene.intrinsics)


def test_a_point_seen_in_too_few_frames_raises(scene):
    rng = np.random.default_rng(8)
    target, tip = near_target_states(1, seed=9)[0]
    scene.pose(target, tip)
    seen = scene.frame(rng)
    blank = np.zeros_like(seen)
    with pytest.raises(NotSeen, match="seen in 1 of 3 frames; at least 2 needed"):
        sight([seen, blank, blank], scene.setup, scene.intrinsics)
    one_of_three = sight(
        [seen, blank, blank], scene.setup, scene.intrinsics, SightingSettings(frames=3, min_frames=1)
    )
    assert one_of_three.target.frames == 1


def test_intrinsics_of_another_size_are_refused(scene):
    rng = np.random.default_rng(10)
    small = scene.frame(rng)[:300, :400]
    with pytest.raises(ValueError, match="the image is 400 x 300 px but the intrinsics are for 800 x 600"):
        detect(small, scene.setup.dictionary, scene.intrinsics, scene.setup.sides_m)


class FakeRGBD:
    """A DepthSource over the scene: its frames, and a depth image (a RealSense's, aligned to
    colour) that reads 1.5 m everywhere but a hole of no readings in the top-left corner."""

    def __init__(self, scene: Scene, rng: np.random.Generator):
        self.scene, self.rng = scene, rng

    @property
    def intrinsics(self):
        return self.scene.intrinsics

    def grab(self) -> np.ndarray:
        return self.scene.frame(self.rng)

    def grab_with_depth(self) -> tuple[np.ndarray, np.ndarray]:
        depth_m = np.full((SETTINGS.height, SETTINGS.width), 1.5)
        depth_m[:100, :100] = 0.0
        return self.grab(), depth_m

    def close(self) -> None:
        pass


class ColourOnly:
    """A FrameSource without depth."""

    def __init__(self, scene: Scene):
        self.scene = scene

    @property
    def intrinsics(self):
        return self.scene.intrinsics

    def grab(self) -> np.ndarray:
        return self.scene.frame(np.random.default_rng(0))

    def close(self) -> None:
        pass


def test_an_rgbd_camera_reports_its_depth_at_each_marker(scene):
    from services.cell.cameras import MarkerCamera, depth_at

    target, tip = near_target_states(1, seed=11)[0]
    scene.pose(target, tip)
    camera = MarkerCamera(FakeRGBD(scene, np.random.default_rng(12)), scene.setup, use_depth=True)
    s = camera.sight()
    assert s.depth_at_markers_m == dict.fromkeys(s.observations, 1.5)
    assert np.isnan(depth_at(np.zeros((10, 10)), np.array([5.0, 5.0])))
    with pytest.raises(ValueError, match="this camera has no depth stream"):
        MarkerCamera(ColourOnly(scene), scene.setup, use_depth=True)


def test_a_cell_that_says_what_it_knows_gets_better_sightings(scene):
    """Issue 31: a camera told that the target lay still and the tool kept its orientation fits
    each sighting with the earlier ones: the still target's sightings add up (its noise averages
    down: without a floor its covariance shrinks with them), the tool's share one rotation; a new
    orientation starts a track of its own."""
    from services.cell.cameras import MarkerCamera

    class SceneSource:
        intrinsics = scene.intrinsics
        rng = np.random.default_rng(12)

        def grab(self):
            return scene.frame(self.rng)

        def close(self):
            pass

    target, tip = near_target_states(1, seed=13)[0]
    camera = MarkerCamera(
        SceneSource(), scene.setup, settings=SightingSettings(frames=2, corner_floor_px=0.0)
    )
    R = kinematics.R_BASE_TOOL_DOWN
    traces = []
    for k in range(4):
        scene.pose(target, tip + np.array([0.0, 0.01 * k, 0.0]))
        seen = camera.sight(tool_rotation_base=R, target_still=k > 0)
        traces.append(np.trace(seen.target.cov_cam_m2))
        true_target = CAMERA.to_camera(target)
        assert np.linalg.norm(seen.target.p_cam_m - true_target) < 2e-3
    assert traces[-1] < 0.6 * traces[0]
    ((_, track),) = camera.tool_tracks
    assert len(track.views) == 4 and track.restarts == 0
    turned = R @ Rotation.from_euler("z", 0.3).as_matrix()
    camera.sight(tool_rotation_base=turned, target_still=True)
    assert len(camera.tool_tracks) == 2
