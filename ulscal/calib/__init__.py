"""Factory calibration: target detection, intrinsics, laser plane, head geometry, calibration file."""
