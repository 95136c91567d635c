"""The paper's task: the camera model, the reward and action shaping, and the ``HandEye-v0`` environment."""
