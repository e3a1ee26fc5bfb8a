"""`python -m cell.cli`: the `cell` console script (the launcher starts its children so)."""

from __future__ import annotations

import sys

from cell.cli import main

sys.exit(main())
