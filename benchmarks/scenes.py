"""A scene generator of its own for judging the vision: marker plates and a needle tip in front of a
camera, rendered by MuJoCo, written apart from the rendered cell (services/cell/scene.py) so that
the vision is measured on scenes it was not tuned on.

A *session* is what one camera sees while a cell works: a target board, and a tool bracket whose
orientation stays fixed (the policy's tool never turns) while it moves to ``poses`` places near the
target (the tip within ``tip_radius_m`` of it). Drawn from its seed:

- the camera: 1280 x 960, vertical field of view 50-65 degrees, barrel distortion k1 in
  [-0.12, 0], k2 in [0, 0.03] (the image carries it: rendered at twice the resolution and
  remapped), the target 1.2-2.2 m in front of it, anywhere in the middle half of the image;
- the target board (light grey, 34 x 24 cm): two markers of 5-7 cm, 20-30 cm apart, the target
  point on the board 8-14 cm above their midpoint, the board turned 0-35 degrees from facing the
  camera about a random axis;
- the tool bracket: one flat plate with two markers of 5-7 cm, 12-16 cm apart, facing the camera
  to within 0-35 degrees about a random axis, and a needle from it to the tip, 4-15 cm behind the
  plate and up to 8 cm below its centre (the lever a tilt error is multiplied by);
- a condition (:data:`CONDITIONS`): light (ambient, a top light, a side light casting shadows),
  print contrast, blur, sensor noise, JPEG, and a bar that may cross one marker.

The truth (each point in the camera frame) is exact. What a user would be told is the
:class:`~services.vision.setup.MarkerSetup`: each marker's id and side, and the point's offset in
each marker's frame (the target's as printed, the tip's as a perfect pivot calibration finds it).

Frames: the world is the camera's OpenCV frame (x right, y down, z forward), metres; a plate's own
frame has x right and y up on its print, z out of its face.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from services.vision.intrinsics import Intrinsics
from services.vision.setup import MarkerSetup, MarkerSpec

WIDTH, HEIGHT = 1280, 960
DICTIONARY = "DICT_4X4_50"
SUPERSAMPLE = 2  # the ideal render's resolution over the image's, for the lens remap


@dataclass(frozen=True)
class Condition:
    """How a session's images are made: light levels (0-1), a side light that casts shadows, the
    print's black and white (0-1), Gaussian blur (px, sigma), sensor noise (grey levels), JPEG
    quality (None: lossless) and whether a bar crosses a marker."""

    name: str
    ambient: float = 0.35
    top: float = 0.5
    side: float = 0.0
    black: float = 0.02
    white: float = 0.95
    blur_px: float = 0.0
    noise: float = 1.0
    jpeg_quality: int | None = None
    occluder: bool = False


CONDITIONS: dict[str, Condition] = {
    c.name: c
    for c in (
        Condition("clean"),
        Condition("dim", ambient=0.08, top=0.14, noise=2.0),
        Condition("side light", ambient=0.12, top=0.1, side=0.6),
        Condition("low contrast", black=0.15, white=0.85),
        Condition("blur + noise", blur_px=0.7, noise=2.0),
        Condition("jpeg", jpeg_quality=90, noise=1.0),
        Condition("occluded", occluder=True),
    )
}


@dataclass(frozen=True)
class Plate:
    """Markers on one flat plate: each marker's id, side and centre on the plate (m, plate frame)."""

    ids: tuple[int, ...]
    sides_m: tuple[float, ...]
    centres_m: tuple[tuple[float, float], ...]
    size_m: tuple[float, float]


@dataclass
class Session:
    """One camera, target board and tool bracket, and the tool's poses (see the module docstring)."""

    seed: int
    condition: Condition
    intrinsics: Intrinsics
    target_plate: Plate
    tool_plate: Plate
    R_cam_target: np.ndarray  # the target board's orientation in the camera frame
    target_cam_m: np.ndarray  # the target point
    target_on_plate_m: np.ndarray  # the target point in the board's frame
    R_cam_tool: np.ndarray  # the tool bracket's orientation, the same at every pose
    tip_on_plate_m: np.ndarray  # the needle tip in the bracket's frame
    tips_cam_m: np.ndarray  # (poses, 3): the tip at each pose
    occluder: tuple[np.ndarray, np.ndarray, float] | None = None  # (from, to, radius) in the camera frame
    side_light_dir: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.3, 0.4]))

    @property
    def setup(self) -> MarkerSetup:
        """What the user tells the vision: the markers and the points' offsets in their frames."""

        def markers(plate: Plate, point_on_plate_m: np.ndarray) -> tuple[MarkerSpec, ...]:
            return tuple(
                MarkerSpec(
                    i,
                    side,
                    (
                        float(point_on_plate_m[0] - cx),
                        float(point_on_plate_m[1] - cy),
                        float(point_on_plate_m[2]),
                    ),
                )
                for i, side, (cx, cy) in zip(plate.ids, plate.sides_m, plate.centres_m, strict=True)
            )

        return MarkerSetup(
            markers(self.target_plate, self.target_on_plate_m),
            markers(self.tool_plate, self.tip_on_plate_m),
            DICTIONARY,
        )

    def tool_origin_cam_m(self, pose: int) -> np.ndarray:
        return self.tips_cam_m[pose] - self.R_cam_tool @ self.tip_on_plate_m


def _turned_from_facing(rng: np.random.Generator, p_cam_m: np.ndarray, max_deg: float) -> np.ndarray:
    """A plate orientation at ``p_cam_m`` whose face points back at the camera, then turned by
    0-``max_deg`` about a random axis in the plate (its tilt to the line of sight), print upright."""
    toward = -p_cam_m / np.linalg.norm(p_cam_m)
    x = np.cross((0.0, -1.0, 0.0), toward)  # camera y is down: the print's "up" is -y
    x /= np.linalg.norm(x)
    y = np.cross(toward, x)
    facing = np.column_stack([x, y, toward])
    tilt = math.radians(rng.uniform(0.0, max_deg))
    azimuth = rng.uniform(0.0, 2 * math.pi)
    axis = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])  # in the plate's own frame
    return facing @ Rotation.from_rotvec(tilt * axis).as_matrix()


def draw_session(seed: int, condition: Condition, poses: int = 10, tip_radius_m: float = 0.1,
                 max_tilt_deg: float = 35.0) -> Session:  # fmt: skip
    """A session from its seed (module docstring)."""
    rng = np.random.default_rng([seed, 31])
    fovy = math.radians(rng.uniform(50.0, 65.0))
    f = (HEIGHT / 2) / math.tan(fovy / 2)
    distortion = (rng.uniform(-0.12, 0.0), rng.uniform(0.0, 0.03), 0.0, 0.0, 0.0)
    intrinsics = Intrinsics.pinhole(f, f, (WIDTH - 1) / 2, (HEIGHT - 1) / 2, WIDTH, HEIGHT, distortion)
    depth = rng.uniform(1.2, 2.2)
    # Anywhere in the middle half of the image.
    u, v = rng.uniform(0.25, 0.75) * WIDTH, rng.uniform(0.3, 0.7) * HEIGHT
    target_cam_m = np.array([(u - WIDTH / 2) / f * depth, (v - HEIGHT / 2) / f * depth, depth])

    side_t = tuple(rng.uniform(0.05, 0.07, 2))
    gap_t = rng.uniform(0.20, 0.30)
    target_plate = Plate((0, 1), side_t, ((-gap_t / 2, 0.0), (gap_t / 2, 0.0)), (gap_t + 0.12, 0.24))
    target_on_plate_m = np.array([rng.uniform(-0.03, 0.03), rng.uniform(0.08, 0.11), 0.0])
    R_cam_target = _turned_from_facing(rng, target_cam_m, max_tilt_deg)

    side_k = tuple(rng.uniform(0.05, 0.07, 2))
    gap_k = rng.uniform(0.12, 0.16)
    tool_plate = Plate((2, 3), side_k, ((-gap_k / 2, 0.0), (gap_k / 2, 0.0)), (gap_k + 0.09, 0.10))
    lever = rng.uniform(0.04, 0.15)
    tip_on_plate_m = np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.08, -0.02), -lever])
    R_cam_tool = _turned_from_facing(rng, target_cam_m, max_tilt_deg)

    # The tip near the target, and in front of the board (towards the camera), as an approach is.
    normal = R_cam_target[:, 2]
    tips: list[np.ndarray] = []
    while len(tips) < poses:
        d = rng.normal(size=3)
        d *= rng.uniform(0.002, tip_radius_m) / np.linalg.norm(d)
        if d @ normal < 0.005:
            continue
        tips.append(target_cam_m + d)
    occluder = None
    if condition.occluder:
        # A dark bar (a cable, a link) across one of the four markers, covering a third to a half.
        which = rng.integers(4)
        plate, R, origin = (
            (target_plate, R_cam_target, target_cam_m - R_cam_target @ target_on_plate_m)
            if which < 2
            else (tool_plate, R_cam_tool, tips[0] - R_cam_tool @ tip_on_plate_m)
        )
        k = which % 2
        centre = origin + R @ np.array([*plate.centres_m[k], 0.0])
        side = plate.sides_m[k]
        toward = -centre / np.linalg.norm(centre)
        direction = R @ Rotation.from_euler("z", rng.uniform(0, math.pi)).apply([1.0, 0.0, 0.0])
        across = np.cross(toward, direction)
        mid = centre + toward * 0.08 + across * side * rng.uniform(0.35, 0.5)
        occluder = (mid - direction * 0.15, mid + direction * 0.15, side * rng.uniform(0.12, 0.2))
    return Session(
        seed=seed,
        condition=condition,
        intrinsics=intrinsics,
        target_plate=target_plate,
        tool_plate=tool_plate,
        R_cam_target=R_cam_target,
        target_cam_m=target_cam_m,
        target_on_plate_m=target_on_plate_m,
        R_cam_tool=R_cam_tool,
        tip_on_plate_m=tip_on_plate_m,
        tips_cam_m=np.array(tips),
        occluder=occluder,
        side_light_dir=np.array([rng.choice([-1.0, 1.0]), rng.uniform(-0.6, 0.2), rng.uniform(0.2, 0.6)]),
    )


def _marker_png(marker_id: int, condition: Condition) -> bytes:
    """The printed marker: black square with its bits and a one-cell white margin, in the print's
    own black and white."""
    aruco = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, DICTIONARY))
    cells = aruco.markerSize + 2
    px = 40
    image = cv2.aruco.generateImageMarker(aruco, marker_id, cells * px)
    image = cv2.copyMakeBorder(image, px, px, px, px, cv2.BORDER_CONSTANT, value=255).astype(float) / 255
    image = (condition.black + (condition.white - condition.black) * image) * 255
    ok, png = cv2.imencode(".png", cv2.cvtColor(image.round().astype(np.uint8), cv2.COLOR_GRAY2RGB))
    assert ok
    return png.tobytes()


def _v(values) -> str:
    """Numbers as MJCF writes a vector."""
    return " ".join(f"{float(v):.9g}" for v in values)


def _quat(R: np.ndarray) -> str:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return f"{w} {x} {y} {z}"


def _plate_xml(name: str, plate: Plate, board_rgba: str) -> tuple[str, str]:
    """(assets, geoms) of one plate: its board and its markers, 1 mm in front of it."""
    assets, geoms = [], []
    w, h = plate.size_m
    geoms.append(f'<geom type="box" size="{w / 2} {h / 2} 0.003" pos="0 0 -0.0031" rgba="{board_rgba}"/>')
    for marker_id, side, (cx, cy) in zip(plate.ids, plate.sides_m, plate.centres_m, strict=True):
        half = side * (8 / 6) / 2  # the texture's margin: 8 cells for the 6 of the black square
        assets.append(
            f'<texture name="{name}{marker_id}" type="2d" file="m{marker_id}.png"/>'
            f'<material name="{name}{marker_id}" texture="{name}{marker_id}" specular="0" shininess="0"/>'
            f'<mesh name="{name}{marker_id}" inertia="shell" texcoord="0 1 1 1 1 0 0 0" face="0 1 2 0 2 3" '
            f'vertex="{_v([-half, -half, 0, half, -half, 0, half, half, 0, -half, half, 0])}"/>'
        )
        geoms.append(
            f'<geom type="mesh" mesh="{name}{marker_id}" material="{name}{marker_id}" pos="{cx} {cy} 0"/>'
        )
    return "".join(assets), "".join(geoms)


def session_model(session: Session) -> tuple[mujoco.MjModel, dict[str, bytes]]:
    """The session's MuJoCo model: the camera at the origin (MuJoCo's camera looks down its -z with
    y up, OpenCV's +z with y down: a half turn about x), the board, the bracket (a mocap body) with
    its needle, the occluder, the lights."""
    condition = session.condition
    fovy_ideal = _ideal_fovy(session.intrinsics)
    target_assets, target_geoms = _plate_xml("t", session.target_plate, "0.8 0.8 0.78 1")
    tool_assets, tool_geoms = _plate_xml("k", session.tool_plate, "0.35 0.37 0.4 1")
    target_origin = session.target_cam_m - session.R_cam_target @ session.target_on_plate_m
    tip = session.tip_on_plate_m
    needle_from = np.array([tip[0], tip[1] + 0.03, -0.004])
    wrist = np.array([tip[0], tip[1] + 0.05, -0.03])  # behind the plate, where a flange would be
    occluder = ""
    if session.occluder is not None:
        a, b, r = session.occluder
        occluder = f'<geom type="capsule" fromto="{_v([*a, *b])}" size="{r}" rgba="0.1 0.1 0.12 1"/>'
    side = session.side_light_dir / np.linalg.norm(session.side_light_dir)
    side_pos = session.target_cam_m - 1.5 * side
    lights = (
        f'<light pos="0 -1 0" dir="0 0.45 1" directional="true" castshadow="false" '
        f'diffuse="{condition.top} {condition.top} {condition.top}" specular="0 0 0"/>'
    )
    if condition.side:
        s = condition.side
        lights += (
            f'<light pos="{_v(side_pos)}" dir="{_v(side)}" directional="false" '
            f'castshadow="true" diffuse="{s} {s} {s}" specular="0 0 0" cutoff="60" attenuation="1 0 0"/>'
        )
    ambient = condition.ambient
    xml = f"""<mujoco>
      <visual>
        <global offwidth="{WIDTH * SUPERSAMPLE + 64}" offheight="{HEIGHT * SUPERSAMPLE + 64}"/>
        <headlight ambient="{ambient} {ambient} {ambient}" diffuse="0 0 0" specular="0 0 0"/>
        <quality shadowsize="4096"/>
      </visual>
      <default><geom contype="0" conaffinity="0"/></default>
      <asset>{target_assets}{tool_assets}</asset>
      <worldbody>
        {lights}
        <camera name="camera" pos="0 0 0" quat="0 1 0 0" fovy="{math.degrees(fovy_ideal)}"/>
        <geom type="plane" size="4 4 0.1" pos="0 0 {session.target_cam_m[2] + 0.6}" rgba="0.45 0.42 0.4 1"/>
        <body name="target" pos="{_v(target_origin)}" quat="{_quat(session.R_cam_target)}">
          {target_geoms}
        </body>
        <body name="tool" mocap="true" pos="0 0 1" quat="{_quat(session.R_cam_tool)}">
          {tool_geoms}
          <geom type="capsule" fromto="{_v([*needle_from, *tip])}" size="0.003" rgba="0.6 0.6 0.62 1"/>
          <geom type="box" size="0.04 0.025 0.02" pos="{_v(wrist)}" rgba="0.25 0.25 0.3 1"/>
        </body>
        {occluder}
      </worldbody>
    </mujoco>"""
    assets = {
        f"m{i}.png": _marker_png(i, condition) for i in (*session.target_plate.ids, *session.tool_plate.ids)
    }
    return mujoco.MjModel.from_xml_string(xml, assets=assets), assets


def _ideal_fovy(intrinsics: Intrinsics) -> float:
    """The ideal (pinhole) render's vertical field of view: wide enough for every image pixel's ray."""
    corners = np.array([[0, 0], [WIDTH - 1, 0], [0, HEIGHT - 1], [WIDTH - 1, HEIGHT - 1],
                        [WIDTH / 2, 0], [0, HEIGHT / 2]], float)  # fmt: skip
    rays = intrinsics.normalised(corners)
    half = max(abs(rays[:, 1]).max(), abs(rays[:, 0]).max() * HEIGHT / WIDTH) * 1.03
    return 2 * math.atan(half)


class SessionRenderer:
    """Renders a session's images: the ideal pinhole image at SUPERSAMPLE times the resolution,
    through the lens by one remap, then blur; :meth:`frames` adds each frame's noise and JPEG."""

    def __init__(self, session: Session):
        self.session = session
        self.model, _ = session_model(session)
        self.data = mujoco.MjData(self.model)
        fovy = _ideal_fovy(session.intrinsics)
        self.ideal_h = HEIGHT * SUPERSAMPLE
        self.ideal_w = int(round(self.ideal_h * (WIDTH / HEIGHT)))
        self.renderer = mujoco.Renderer(self.model, self.ideal_h, self.ideal_w)
        f_ideal = (self.ideal_h / 2) / math.tan(fovy / 2)
        # Each image pixel's sub-pixels' rays, through the ideal image.
        step = 1.0 / SUPERSAMPLE
        offsets = -0.5 + step / 2 + step * np.arange(SUPERSAMPLE)
        uu, vv = np.meshgrid(
            (np.arange(WIDTH)[:, None] + offsets[None]).ravel(),
            (np.arange(HEIGHT)[:, None] + offsets[None]).ravel(),
        )
        rays = session.intrinsics.normalised(np.column_stack([uu.ravel(), vv.ravel()]))
        shape = uu.shape
        self.map_x = (rays[:, 0] * f_ideal + (self.ideal_w - 1) / 2).reshape(shape).astype(np.float32)
        self.map_y = (rays[:, 1] * f_ideal + (self.ideal_h - 1) / 2).reshape(shape).astype(np.float32)

    def image(self, pose: int) -> np.ndarray:
        """The noise-free image (grey, float32) of the tool at ``pose``."""
        self.data.mocap_pos[0] = self.session.tool_origin_cam_m(pose)
        mujoco.mj_forward(self.model, self.data)
        self.renderer.update_scene(self.data, camera="camera")
        ideal = cv2.cvtColor(self.renderer.render(), cv2.COLOR_RGB2GRAY).astype(np.float32)
        fine = cv2.remap(ideal, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        image = cv2.resize(fine, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA)
        if self.session.condition.blur_px > 0:
            image = cv2.GaussianBlur(image, (0, 0), self.session.condition.blur_px)
        return image

    def frames(self, image: np.ndarray, count: int, rng: np.random.Generator) -> list[np.ndarray]:
        """``count`` frames of a still scene: the image with the sensor's noise, 8 bits, JPEG."""
        out = []
        for _ in range(count):
            frame = np.clip(image + rng.normal(0.0, self.session.condition.noise, image.shape), 0, 255)
            frame = frame.round().astype(np.uint8)
            if self.session.condition.jpeg_quality is not None:
                ok, jpeg = cv2.imencode(
                    ".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, self.session.condition.jpeg_quality]
                )
                frame = np.asarray(cv2.imdecode(jpeg, cv2.IMREAD_GRAYSCALE))
            out.append(frame)
        return out

    def close(self) -> None:
        self.renderer.close()
