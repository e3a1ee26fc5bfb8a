"""Reads `sim/truth` from inside a test host (a namespace) and writes it to a file.

    python -m tests.e2e.probe --connect tcp/10.77.0.1:7447 --cell ID --out truth.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cell.bench.truth import query_truth
from cell.bus.session import open_session
from cell.config import BusSection


def main() -> None:
    """Connect as a client, ask the sim for its truth, save it."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--connect", required=True)
    parser.add_argument("--cell", required=True)
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    bus = BusSection(mode="client", listen=[], connect=[args.connect])
    with open_session(bus, role="control") as session:
        Path(args.out).write_text(json.dumps(query_truth(session, args.cell)))


if __name__ == "__main__":
    main()
