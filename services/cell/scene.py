"""What the simulated cell's camera looks at, and how it forms an image: the arm of ur_arm.xml with
a marker plate on the tool and one at the target, rendered by MuJoCo offscreen, through a lens.

The rig (where the plates are) is the cell's truth, as a real cell's is: the client is told the
markers' ids and sizes and the target point's offset on its marker (what a user prints and
measures), never where the tool plate sits on the flange; it finds the needle tip on that plate by
a pivot calibration (``handeye vision tip-offset``), as on a real cell.

Layout (``TARGET_PLATES_M``, ``TOOL_PLATES_M``), chosen by rendering episodes and counting what was
hidden. The tool's plates face the model's nominal camera (a user turns the tool's bracket towards
the camera; the policy's tool orientation is fixed, so they keep facing it); the target's lean
back 25 deg from facing it (``TARGET_TILT_DEG``: a facing plate's tilt is barely seen). The
target point has two markers, 15 cm either side and 12 cm below it, so the needle
comes down onto it without crossing them; the tool has two, 7 cm either side of the needle, 5 cm
above the tip and 10 cm towards the camera, in front of the wrist. Two a point, spaced differently
on the target and the tool, so that one plate can hide one marker of the other point but never
both: over 200 episodes of 10 hidden placements (home to target, 6 poses each, 2 grey levels of
noise) one marker of a point was hidden in 7 % of the poses and both in none, where one marker a
point, or pairs spaced alike, lost a point in 10-25 % of the episodes.

The image: MuJoCo renders an ideal pinhole image (OpenCV's convention: the principal point of a
W x H render is ((W - 1) / 2, (H - 1) / 2), f = (H / 2) / tan(fovy / 2)); the lens is applied
afterwards by one remap (each output pixel averages the ideal render where its undistorted rays
land), so the images carry exactly the distortion of :attr:`RenderSettings.intrinsics`, and
per-pixel Gaussian noise is added to each frame taken.

Run with ``MUJOCO_GL=egl`` on a machine without a display (Mesa's EGL renders on the CPU).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import mujoco
import numpy as np

from services.cell.choices import RENDERED_DISTORTION, RENDERED_FOVY_DEG
from services.robot import kinematics
from services.robot.arms import UR10, Arm
from services.robot.model import arm_spec
from services.task.camera import CameraPose, R_mujoco_from_opencv, quaternion_from_R
from services.vision.intrinsics import Intrinsics
from services.vision.markers import dictionary
from services.vision.setup import MarkerSetup, MarkerSpec

# Where the plates are. Target plates: each marker's centre from the target point, in the plates'
# frame (x right, y up on the print), m. Tool plates: each one's centre from the needle tip, m:
# along the plates' x, up (base z) and towards the camera.
TARGET_PLATES_M: tuple[tuple[float, float], ...] = ((-0.15, -0.12), (0.15, -0.12))
TOOL_PLATES_M: tuple[tuple[float, float, float], ...] = ((-0.07, 0.05, 0.1), (0.07, 0.05, 0.1))
# The target's plates lean back this far from facing the nominal camera. A plate that faces the
# camera has its tilt about the print's x fixed only at second order (its foreshortening goes as
# cos), and the target point 12 cm below the markers turns that tilt into millimetres of depth: on
# the rendered cell the target was seen 2.5-2.8 mm (1 sigma) deep, and 6.5 mm off, facing; leaning
# back 25 deg, 0.9-1.6 mm. (Tilting the tool's plates too hid them at 5 of the plan's first 9
# poses; the tool's rotation is shared by every sighting at its orientation instead.)
TARGET_TILT_DEG = 25.0
# Texture pixels per marker cell: crisp at every distance the camera sees a plate from.
_PX_PER_CELL = 32


@dataclass(frozen=True)
class RenderSettings:
    """The rendered camera: image size, vertical field of view, lens distortion (OpenCV's vector,
    applied to the image), and per-pixel noise (std, grey levels of 255)."""

    width: int = 1280
    height: int = 960
    fovy_deg: float = 45.0
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    image_noise: float = 2.0

    def __post_init__(self) -> None:
        if not (16 <= self.width <= 4096 and 16 <= self.height <= 4096):
            raise ValueError(f"the image is 16-4096 px a side, got {self.width} x {self.height}")
        if not 5.0 <= self.fovy_deg <= 120.0:
            raise ValueError(f"fovy_deg must be 5-120, got {self.fovy_deg}")
        if not (math.isfinite(self.image_noise) and 0 <= self.image_noise <= 50):
            raise ValueError(f"image_noise is a grey-level std, 0-50, got {self.image_noise}")
        self.intrinsics  # noqa: B018 - validates the distortion vector

    @property
    def focal_px(self) -> float:
        return (self.height / 2) / math.tan(math.radians(self.fovy_deg) / 2)

    @property
    def intrinsics(self) -> Intrinsics:
        """The exact intrinsics of the images this camera delivers."""
        f = self.focal_px
        return Intrinsics.pinhole(
            f, f, (self.width - 1) / 2, (self.height - 1) / 2, self.width, self.height, self.distortion
        )


# The rendered cell's camera unless told otherwise (services.cell.choices says why these).
RENDERED_CAMERA = RenderSettings(fovy_deg=RENDERED_FOVY_DEG, distortion=RENDERED_DISTORTION)


@dataclass(frozen=True)
class MarkerRig:
    """Where the plates are: the marker setup a client is told (with the target point's offset on
    each target marker; the tool markers' tip offsets left at zero, for a pivot calibration to
    find) and the tool plates' poses in the flange frame (hidden). ``R_base_plate`` is the tool
    plates' orientation in the base frame at the policy's tool orientation, facing the nominal
    camera, marker y up; ``R_base_target`` the target plates', leaning back from facing it."""

    setup: MarkerSetup
    R_base_plate: np.ndarray
    p_flange_tool_plates_m: tuple[np.ndarray, ...]
    R_base_target: np.ndarray

    @property
    def R_flange_plate(self) -> np.ndarray:
        return kinematics.R_BASE_TOOL_DOWN.T @ self.R_base_plate

    @property
    def tip_offsets_marker_m(self) -> dict[int, np.ndarray]:
        """The truth a pivot calibration estimates: the tip in each tool marker's frame, by id."""
        return {
            marker.id: self.R_flange_plate.T @ (kinematics.TOOL_OFFSET_M - p)
            for marker, p in zip(self.setup.tool, self.p_flange_tool_plates_m, strict=True)
        }

    @classmethod
    def facing(
        cls,
        nominal_camera: CameraPose,
        look_at_base_m: np.ndarray,
        side_m: float = 0.06,
        dictionary: str = "DICT_4X4_50",
        target_plates_m: tuple[tuple[float, float], ...] = TARGET_PLATES_M,
        tool_plates_m: tuple[tuple[float, float, float], ...] = TOOL_PLATES_M,
    ) -> MarkerRig:
        """Plates of ``side_m`` turned towards ``nominal_camera`` as seen from ``look_at_base_m``
        (the middle of the trained box), target markers first (ids 0, 1, ...), then the tool's."""
        normal = nominal_camera.position_m - np.asarray(look_at_base_m, float)
        normal /= np.linalg.norm(normal)
        x = np.cross((0.0, 0.0, 1.0), normal)
        x /= np.linalg.norm(x)
        y = np.cross(normal, x)
        R_base_plate = np.column_stack([x, y, normal])
        # The target's plates lean back about the print's x: the camera sees them obliquely.
        tilt = math.radians(TARGET_TILT_DEG)
        leaning = math.cos(tilt) * normal + math.sin(tilt) * y
        R_base_target = np.column_stack([x, np.cross(leaning, x), leaning])
        target = tuple(MarkerSpec(i, side_m, (-cx, -cy, 0.0)) for i, (cx, cy) in enumerate(target_plates_m))
        tool = tuple(MarkerSpec(len(target) + i, side_m) for i in range(len(tool_plates_m)))
        plates_flange = tuple(
            kinematics.TOOL_OFFSET_M
            + kinematics.R_BASE_TOOL_DOWN.T
            @ (side * x + height * np.array([0.0, 0.0, 1.0]) + forward * normal)
            for side, height, forward in tool_plates_m
        )
        return cls(MarkerSetup(target, tool, dictionary), R_base_plate, plates_flange, R_base_target)

    def target_pose(self, target_base_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(position_m, quaternion_wxyz)`` of the target body for a target point at
        ``target_base_m``: the body sits at the point, its plates around it."""
        return np.asarray(target_base_m, float), quaternion_from_R(self.R_base_target)


def marker_texture(dictionary_name: str, marker_id: int) -> tuple[np.ndarray, float]:
    """The printed marker: black square with its bits and a one-cell white margin, RGB uint8, and
    the plate's side over the black square's side."""
    aruco = dictionary(dictionary_name)
    cells = aruco.markerSize + 2  # the bits and the black border
    image = cv2.aruco.generateImageMarker(aruco, marker_id, cells * _PX_PER_CELL)
    margin = _PX_PER_CELL
    image = cv2.copyMakeBorder(image, margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255)
    return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB), (cells + 2) / cells


def rendered_model(rig: MarkerRig, settings: RenderSettings, arm: Arm = UR10) -> mujoco.MjModel:
    """The arm's model with the two marker plates and an offscreen buffer for ``settings``' ideal render."""
    spec = arm_spec(arm)
    width, height, fovy_deg = _ideal_render(settings)
    spec.visual.global_.offwidth = max(width, 640)
    spec.visual.global_.offheight = max(height, 480)
    # Markers are matte prints, lit by the room (ambient), the camera's side (headlight) and the
    # cell's top light, and never to white saturation: a clipped white side moves the edge's
    # gradient towards the black side (8 mm of depth at 1.9 m on an 8 cm marker, measured).
    spec.visual.headlight.ambient = [0.25, 0.25, 0.25]
    spec.visual.headlight.diffuse = [0.35, 0.35, 0.35]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]
    spec.camera("camera").fovy = fovy_deg
    # No cast shadows: a shadow's edge across a marker's white margin is a second edge the corner
    # fit would have to reject (0.4 px of error where the tool's shadow crossed a target marker).
    spec.light("top").castshadow = False
    assets: dict[str, bytes] = {}
    setup = rig.setup
    plates = [("target", m, "target", -m.offset, np.eye(3)) for m in setup.target] + [
        ("tool", m, "wrist_3_link", *_flange_in_wrist_3(p, rig.R_flange_plate, arm))
        for m, p in zip(setup.tool, rig.p_flange_tool_plates_m, strict=True)
    ]
    for role, marker, body, pos, R in plates:
        name = f"{role}_{marker.id}"
        texture, scale = marker_texture(setup.dictionary, marker.id)
        ok, png = cv2.imencode(".png", texture)
        assets[f"{name}.png"] = png.tobytes()
        spec.add_texture(name=name, type=mujoco.mjtTexture.mjTEXTURE_2D, file=f"{name}.png")
        material = spec.add_material(name=f"{name}_print", specular=0.0, shininess=0.0, rgba=[1, 1, 1, 1])
        material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = name
        h = marker.side_m * scale / 2
        spec.add_mesh(
            name=f"{name}_plate",
            uservert=[-h, -h, 0, h, -h, 0, h, h, 0, -h, h, 0],
            # texture v runs down the image: the print's top edge is the plate's +y edge
            usertexcoord=[0, 1, 1, 1, 1, 0, 0, 0],
            userface=[0, 1, 2, 0, 2, 3],
            inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL,
        )
        spec.body(body).add_geom(
            name=f"{name}_marker",
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=f"{name}_plate",
            material=f"{name}_print",
            pos=pos,
            quat=quaternion_from_R(R),
            contype=0,
            conaffinity=0,
            group=1,
            mass=0.0,
        )
    spec.assets = assets
    return spec.compile()


def board_model(
    board_image: np.ndarray, width_m: float, height_m: float, settings: RenderSettings
) -> mujoco.MjModel:
    """A printed board (e.g. a ChArUco board, grey uint8) on a plate that a hand holds in front of
    the camera: the mocap body ``board`` (plate centre, x right and y up on the print, z out of
    it), and the camera ``camera`` at the origin, for intrinsics calibration."""
    width, height, fovy_deg = _ideal_render(settings)
    ok, png = cv2.imencode(".png", cv2.cvtColor(board_image, cv2.COLOR_GRAY2RGB))
    w, h = width_m / 2, height_m / 2
    xml = f"""<mujoco>
      <visual><global offwidth="{max(width, 640)}" offheight="{max(height, 480)}"/>
        <headlight ambient="0.45 0.45 0.45" diffuse="0.4 0.4 0.4" specular="0 0 0"/></visual>
      <asset><texture name="board" type="2d" file="board.png"/>
        <material name="board" texture="board" specular="0" shininess="0"/>
        <mesh name="board" inertia="shell" vertex="{-w} {-h} 0 {w} {-h} 0 {w} {h} 0 {-w} {h} 0"
              texcoord="0 1 1 1 1 0 0 0" face="0 1 2 0 2 3"/></asset>
      <worldbody>
        <body name="board" mocap="true">
          <geom type="mesh" mesh="board" material="board" contype="0" conaffinity="0"/>
        </body>
        <body name="camera_mount"><camera name="camera" fovy="{fovy_deg}"/></body>
      </worldbody>
    </mujoco>"""
    return mujoco.MjModel.from_xml_string(xml, assets={"board.png": png.tobytes()})


def _flange_in_wrist_3(
    p_flange_m: np.ndarray, R_flange: np.ndarray, arm: Arm
) -> tuple[np.ndarray, np.ndarray]:
    """A flange-frame pose (point, rotation) in the wrist_3 body, where the arm's chain puts the
    flange (the nominal DH: d6 up its z)."""
    F = np.array(arm.chain().flange)
    return F[:3, :3] @ np.asarray(p_flange_m, float) + F[:3, 3], F[:3, :3] @ R_flange


# With a lens, the ideal render is made at this many times the output's resolution, sampled at
# that resolution and averaged down: sampling a sharp edge once per pixel at arbitrary phases
# moves it by up to 0.1 px (measured: corner errors 0.09 px median at k1 = -0.08, against
# 0.02 px without a lens), averaging OVERSAMPLE^2 samples per pixel does not.
OVERSAMPLE = 2


def _ideal_render(settings: RenderSettings) -> tuple[int, int, float]:
    """The pinhole render (width, height, fovy) the lens samples from: the output's own when it
    has no distortion; else one at OVERSAMPLE times the output's focal length, wide enough for
    every output pixel's undistorted ray."""
    if not any(settings.distortion):
        return settings.width, settings.height, settings.fovy_deg
    extent = np.abs(_output_rays(settings, OVERSAMPLE)).max(axis=0)
    f = settings.focal_px * OVERSAMPLE
    width = int(2 * math.ceil(extent[0] * f + 2))
    height = int(2 * math.ceil(extent[1] * f + 2))
    return width, height, math.degrees(2 * math.atan((height / 2) / f))


def _output_rays(settings: RenderSettings, oversample: int = 1) -> np.ndarray:
    """The undistorted normalised ray (H*W*oversample^2, 2) through each of ``oversample`` x
    ``oversample`` points evenly spread over every output pixel, row-major on the fine grid."""
    step = 1.0 / oversample
    start = -0.5 + step / 2  # the fine points' centres within the pixel [-0.5, 0.5)
    u = np.arange(settings.width * oversample) * step + start
    v = np.arange(settings.height * oversample) * step + start
    uu, vv = np.meshgrid(u, v)
    return settings.intrinsics.normalised(np.column_stack([uu.ravel(), vv.ravel()]))


class CameraRenderer:
    """Renders the cell's camera for one MjData: the ideal image, then the lens."""

    def __init__(self, model: mujoco.MjModel, settings: RenderSettings):
        self.settings = settings
        width, height, _ = _ideal_render(settings)
        self._renderer = mujoco.Renderer(model, height, width)
        # What a camera sees: geoms only, not the model's marker sites (tip, target spheres).
        self._options = mujoco.MjvOption()
        self._options.sitegroup[:] = 0
        self._lens: tuple[np.ndarray, np.ndarray] | None = None
        if any(settings.distortion):
            f = settings.focal_px * OVERSAMPLE
            rays = _output_rays(settings, OVERSAMPLE)
            shape = (settings.height * OVERSAMPLE, settings.width * OVERSAMPLE)
            map_x = (rays[:, 0] * f + (width - 1) / 2).reshape(shape).astype(np.float32)
            map_y = (rays[:, 1] * f + (height - 1) / 2).reshape(shape).astype(np.float32)
            self._lens = (map_x, map_y)

    def render(self, data: mujoco.MjData) -> np.ndarray:
        """The camera's noise-free image, BGR uint8 (H, W, 3)."""
        self._renderer.update_scene(data, camera="camera", scene_option=self._options)
        image = cv2.cvtColor(self._renderer.render(), cv2.COLOR_RGB2BGR)
        if self._lens is None:
            return image
        fine = cv2.remap(image, *self._lens, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        return cv2.resize(fine, (self.settings.width, self.settings.height), interpolation=cv2.INTER_AREA)

    def close(self) -> None:
        self._renderer.close()


def mujoco_camera_quaternion(camera: CameraPose) -> np.ndarray:
    """The MuJoCo camera body's orientation for an OpenCV camera pose."""
    return quaternion_from_R(R_mujoco_from_opencv(camera.R_base_cam))
