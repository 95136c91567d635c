"""Serving trained models: joint goals for camera-seen targets (``/predict``) and one closed-loop step
(``/act``)."""
