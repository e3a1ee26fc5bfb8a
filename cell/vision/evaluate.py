"""Scoring detections against ground truth (tests and benchmarks only)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cell.geometry import axis_diff_deg, match_gated
from cell.vision.pose import Detection

__all__ = ["MATCH_GATE_M", "Match", "axis_diff_deg", "match", "true_yaw"]

# How far (xy) a detection may lie from a true pellet and still be that pellet: the
# evaluation gate of every perception score. Not the controller's tracking gate
# (trees/tracks.py), which is how far a pellet may move between two looks.
MATCH_GATE_M = 0.015


@dataclass
class Match:
    """One detection paired with the true pellet it is."""

    truth_id: int
    true_state: str
    detected_state: str
    method: str
    in_cluster: bool
    truly_clustered: bool
    position_error_mm: float
    yaw_error_deg: float | None
    inclination_error_deg: float = 0.0  # |detected − true| axis angle above the table
    detection: int = -1  # its index in the detections matched


def true_yaw(quat: Sequence[float]) -> float:
    """Yaw of a pellet's axis (its body z) projected on the table, in [0, π)."""
    x, y, z, w = quat
    ax = 2 * (x * z + w * y)
    ay = 2 * (y * z - w * x)
    return math.atan2(ay, ax) % math.pi


def match(
    detections: Sequence[Detection], truth: Sequence[dict[str, Any]], gate: float = MATCH_GATE_M
) -> tuple[list[Match], list[int], int]:
    """Pair detections with true pellets (gated Hungarian on xy distance, `match_gated`).

    Returns the matches, the ids of true pellets nobody found, and the number of
    detections that match no pellet.
    """
    if not detections or not truth:
        return [], [int(t["id"]) for t in truth], len(detections)
    pairs = match_gated([d.position for d in detections], [t["position"] for t in truth], gate)
    out: list[Match] = []
    used_t, used_d = set(), set()
    for r, c in pairs:
        d, t = detections[r], truth[c]
        used_t.add(c)
        used_d.add(r)
        err = float(np.linalg.norm(np.subtract(d.position, t["position"])) * 1000)
        yaw_err = None
        if d.yaw is not None and t["state"] != "standing":
            yaw_err = axis_diff_deg(d.yaw, true_yaw(t["quat"]))
        incl_err = abs(math.degrees(float(d.inclination) - float(t.get("inclination", 0.0))))
        out.append(
            Match(
                int(t["id"]),
                t["state"],
                d.state,
                d.method,
                d.in_cluster,
                bool(t.get("touching")),
                err,
                yaw_err,
                incl_err,
                r,
            )
        )
    missed = [int(truth[i]["id"]) for i in range(len(truth)) if i not in used_t]
    return out, missed, len(detections) - len(used_d)
