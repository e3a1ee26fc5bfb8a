"""Workers: the bus peers that serve the perception library (`cell perception`).

May import: `cell.bus`, `cell.config`, `cell.geometry`, `cell.vision`. Never the sim,
PyBullet, the controller (`trees`) or the benchmarks.
"""
