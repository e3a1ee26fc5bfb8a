"""Reading the simulator's ground truth over the bus: the bench's privilege, nobody else's.

`sim/truth` is what the scores are measured against, so only the benchmarks (and the
tests) may read it; the controller and the perception workers know the world only
through the robot, the camera and perception. `cell run --truth FILE` is a bench hook
too: the launcher hands the end-of-run query to `save_truth` here.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import zenoh

from cell.bus import keys
from cell.bus.client import request_json
from cell.bus.codec import BusError
from sim.truth import SIM_TRUTH

logger = logging.getLogger(__name__)

TRUTH_TIMEOUT_S = 10.0


def query_truth(session: zenoh.Session, cell_id: str) -> dict[str, Any]:
    """The simulator's truth now; raises BusError if it does not answer."""
    return request_json(session, keys.key(cell_id, SIM_TRUTH), {}, timeout=TRUTH_TIMEOUT_S)


def save_truth(session: zenoh.Session, cell_id: str, path: Path) -> None:
    """Write the truth at the end of a run to `path` (an error is logged, not raised)."""
    try:
        truth = query_truth(session, cell_id)
    except BusError as exc:
        logger.error("no sim/truth at the end of the run: %s", exc)
        return
    path.write_text(json.dumps(truth, indent=1))


def main() -> None:
    """`python -m cell.bench.truth --connect E --cell ID --out FILE`: sim/truth to a file.

    For a bench or test that must ask from inside another host (a network namespace).
    """
    import argparse

    from cell.bus.session import open_session
    from cell.config import BusSection

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--connect", required=True)
    parser.add_argument("--cell", required=True)
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    bus = BusSection(mode="client", listen=[], connect=[args.connect])
    with open_session(bus, role="control") as session:
        Path(args.out).write_text(json.dumps(query_truth(session, args.cell)))


if __name__ == "__main__":
    main()
