"""monopick's cell core: the layers below the controller, the workers and the command line.

What lives here, top to bottom (the `layers` contract in pyproject.toml enforces it; a
layer imports only the layers below it, and `|` siblings not each other):

- `cell.cli`: the `cell` command, its launcher, monitor and calibration command.
- `cell.bench`: benchmarks and demos; with the sim and the tests, the only readers of
  ground truth (`sim.truth`).
- `cell.workers`: the perception worker peer (beside `trees` and `drivers.bullet`).
- `cell.vision` | `cell.planning`: pure algorithms (beside `sim`); no simulator, no I/O.
  Below them the driver core (`drivers`, without `drivers.bullet`).
- `cell.geometry`: pose math; `cell.bus`: the bus contract (keys, codecs, sessions,
  messages); `cell.stations`: the station layout; at the bottom `cell.config`, the config,
  and `cell.pellet`, the pellet facts perception, controller and ground truth share.
"""

__version__ = "0.1.0"
