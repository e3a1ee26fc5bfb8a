"""Facts about a pellet that perception, the controller and the sim's ground truth share.

A pellet that does not stand lies on the table (`sleeping`) or leans on another pellet
(`slant`). Where one ends and the other begins decides three things that must agree:
the state perception reports, whether the change-over lays a held pellet flat before
standing it up, and the state the ground truth gives the pellet when the benchmark
scores perception. So the boundary is defined here, once.
"""

from __future__ import annotations

import math

# A lying pellet whose axis rises this far above the table (or more) is slant, below it
# sleeping. A sleeping pellet rests flat (0°) and a slant one leans at tens of degrees on
# its neighbour: the boundary stays clear of both and of the pose's inclination noise.
SLANT_MIN_DEG = 10.0
SLANT_MIN = math.radians(SLANT_MIN_DEG)
