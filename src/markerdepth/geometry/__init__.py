"""NumPy geometry of a planar marker seen by a camera.

``camera`` (intrinsics, lens distortion, camera files), ``planar`` (corners, areas,
homographies, the marker's pose by IPPE, view angles), ``uncertainty`` (corner covariance
propagated to any result), ``lsq`` (the one Levenberg-Marquardt solver and its statistics),
``calibration`` (camera calibration from boards or from the marker's own captures).
"""
