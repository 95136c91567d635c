"""The camera side of a real cell: images in, the target and the needle tip in the camera frame out.

Pure OpenCV and numpy, nothing of the robot or the service: ``intrinsics`` (the pinhole and lens
model, its files), ``markers`` (ArUco and AprilTag sightings with unbiased corners and their pose),
``sighting`` (K frames averaged into one pair of points with their covariance), ``pivot`` (the tip
offset in the tool marker's frame), ``charuco`` (intrinsics from board images) and ``annotate``
(the frame a person looks at). The cameras that feed it live in :mod:`services.cell`.
"""
