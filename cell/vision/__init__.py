"""Vision: calibration, segmentation, pose and holes, as pure functions."""
