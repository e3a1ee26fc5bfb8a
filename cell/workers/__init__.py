"""Workers: the bus peers that serve the perception library (`cell perception`).

May import: `cell.vision`, `cell.planning`, `cell.geometry`, `cell.bus`, `cell.stations`,
`cell.config`. Never the sim or PyBullet, the drivers (the robot is reached over the
bus), the controller (`trees`), the benchmarks or the command line.
"""
