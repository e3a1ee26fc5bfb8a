"""The cell controller: behaviour-tree stages, placement subtrees, the factory, the run loop.

It knows the world only through the bus. May import: `cell.planning`, `cell.vision` (pure
functions), `cell.geometry`, `cell.bus`, `cell.stations`, `cell.config`, py_trees. Never
the sim, PyBullet or `sim.truth`, the drivers, the perception worker (`cell.workers`),
the benchmarks or the command line.
"""
