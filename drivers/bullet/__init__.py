"""The PyBullet implementation of the robot driver: KUKA iiwa model, IK, gripper, driver peer.

May import: `drivers` (the core), `sim` (the world it drives; `sim.truth` too, since the
driver peer serves `sim/truth`), `cell.geometry`, `cell.bus`, `cell.stations`,
`cell.config`, PyBullet. Never the controller (`trees`), the perception worker, the
benchmarks or the command line.
"""
