"""The UR10 with its needle: MJCF model, kinematics, task workspace and MuJoCo simulation."""
