"""Vision: calibration, segmentation, pose, holes and overlays, as pure functions.

Frames and camera models in, regions and detections out; no I/O, no processes (the
perception worker serves them). May import `cell.geometry`, `cell.bus` (the messages),
`cell.stations`, `cell.config`, OpenCV, NumPy, scikit-learn. Never the sim or PyBullet,
the benchmarks or demos (`cell.bench`), `cell.planning`, the workers or the controller.
"""
