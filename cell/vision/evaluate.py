"""Scoring detections against ground truth (tests and benchmarks only)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from cell.vision.pose import Detection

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


def true_yaw(quat: Sequence[float]) -> float:
    """Yaw of a pellet's axis (its body z) projected on the table, in [0, π)."""
    x, y, z, w = quat
    ax = 2 * (x * z + w * y)
    ay = 2 * (y * z - w * x)
    return math.atan2(ay, ax) % math.pi


def axis_diff_deg(a: float, b: float) -> float:
    """Difference of two axis angles modulo π, in degrees."""
    d = abs(a - b) % math.pi
    return math.degrees(min(d, math.pi - d))


def match(
    detections: Sequence[Detection], truth: Sequence[dict[str, Any]], gate: float = MATCH_GATE_M
) -> tuple[list[Match], list[int], int]:
    """Pair detections with true pellets (Hungarian on xy distance, gated).

    Returns the matches, the ids of true pellets nobody found, and the number of
    detections that match no pellet.
    """
    if not detections or not truth:
        return [], [int(t["id"]) for t in truth], len(detections)
    D = np.array(
        [
            [
                np.hypot(d.position[0] - t["position"][0], d.position[1] - t["position"][1])
                for t in truth
            ]
            for d in detections
        ]
    )
    rows, cols = linear_sum_assignment(D)
    out: list[Match] = []
    used_t, used_d = set(), set()
    for r, c in zip(rows, cols, strict=True):
        if D[r, c] > gate:
            continue
        d, t = detections[r], truth[c]
        used_t.add(c)
        used_d.add(r)
        err = float(np.linalg.norm(np.subtract(d.position, t["position"])) * 1000)
        yaw_err = None
        if d.yaw is not None and t["state"] != "standing":
            yaw_err = axis_diff_deg(d.yaw, true_yaw(t["quat"]))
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
            )
        )
    missed = [int(truth[i]["id"]) for i in range(len(truth)) if i not in used_t]
    return out, missed, len(detections) - len(used_d)
