"""The simulated cell: the PyBullet world, pellets, stations, rendering and ground truth.

May import: the driver core, `cell.geometry`, `cell.bus`, `cell.stations`, `cell.config`,
PyBullet. Never vision or planning (the sim must not use what it is used to score), the
processes (`trees`, `cell.workers`, `drivers.bullet`), the benchmarks or the command line.
`sim.truth` may be imported only by `sim`, `drivers.bullet` and `cell.bench`.
"""
