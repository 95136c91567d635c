"""What a cell's flags accept, in a module that imports nothing: ``handeye``'s parser states these
in its help, and building it must not load the cell (MuJoCo, OpenCV, scipy) that uses them."""

from __future__ import annotations

CAMERA_FORMS = (
    "sim (the simulated cell's 3-D point camera)",
    "rendered (the simulated cell seen through markers, rendered by MuJoCo)",
    "opencv:DEV, files:GLOB, realsense[:SERIAL] (a real camera: needs --markers, and --intrinsics "
    "unless it has its own)",
)
ROBOT_FORMS = ("sim (the simulated UR10)", "ur-rtde:HOST (a real UR over RTDE)")

# The rendered cell's camera unless told otherwise: a 1280 x 960 industrial camera with a wide lens
# (60 degrees vertical: a placement turned 15 degrees still sees the whole box and its markers) and
# its barrel distortion, which the vision must undo.
RENDERED_FOVY_DEG = 60.0
RENDERED_DISTORTION = (-0.08, 0.02, 0.0, 0.0, 0.0)
