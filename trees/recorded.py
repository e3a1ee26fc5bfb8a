"""The run report rebuilt from what a run put on the bus (a recording's events and metrics).

The controller builds its report (`trees.report.RunReport`) from the events it
publishes, so the same code fed the recorded events gives the same pellets and counts.
Three things reach the report by other ways than events, and each comes back from the
bus too: the sim time of an event is in the event (`sim_time`); the cycle by stage of
a placed pellet, which the controller measures from its ticks, rides on `place.done`
(`breakdown_s`); and the run's totals that come from timings (motions, perception) and
clocks (sim and wall time), and its time by behaviour (ticks too), are in the last
`metrics` the controller published, which it does after its `done` event. A run
recorded only in part (the recorder started late) gives the report of the part it saw.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from cell.config import CellConfig
from trees.report import RunReport

CLOCKS = ("sim_time_s", "wall_time_s")  # totals from the last metrics, with timing()'s


def rebuild_report(cfg: CellConfig, events: Iterable[dict[str, Any]],
                   last_metrics: dict[str, Any] | None = None,
                   placement: str | None = None) -> dict[str, Any]:
    """The run report of `--report FILE` from the events in their order and the last metrics.

    `placement` (the recorded run's placement mode or plug-in) names the placement when
    it differs from `cfg`'s.
    """
    run = RunReport(cfg)
    for event in events:
        if "sim_time" in event:
            run.on_state(float(event["sim_time"]))  # the controller's clock when it emitted
        run.on_event(dict(event))
    report = run.report()
    if placement:
        report["placement"] = placement
    totals = report["totals"]
    for name in (*run.timing(), *CLOCKS):
        if last_metrics is not None and name in last_metrics:
            totals[name] = last_metrics[name]
    if last_metrics is not None and "time_by_behaviour_s" in last_metrics:
        report["time_by_behaviour_s"] = last_metrics["time_by_behaviour_s"]
    return report
