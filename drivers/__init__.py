"""Drivers: the core (`base`, `errors`, `motion`, `transforms`), `drivers.bullet` (the
simulated arm) and `drivers.camera` (a real camera, `cell camera`).

The core is what any robot implements and uses: the `Robot` device interface, motion
errors, Ruckig trajectories, pose math. It knows no simulator: it may import
`cell.geometry`, `cell.bus`, `cell.stations`, `cell.config`, Ruckig, SciPy; never `sim`,
PyBullet, `drivers.bullet`, the algorithms or anything above them. A new core module is
added to the `driver-core` and `layers` contracts in pyproject.toml (a test checks).
`drivers.camera` stands beside `drivers.bullet`, a process of its own that knows no
simulator either (the `camera-real` contract).
"""
