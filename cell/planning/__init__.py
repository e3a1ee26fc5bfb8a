"""Pick planning: Algorithm 3's sections, cases and paths, and the next-pick policy.

Pure functions: detections in (bus JSON or `Obs`), plans out; no I/O, no processes.
May import `cell.geometry`, `cell.bus` (the messages a plan is), `cell.stations`,
`cell.config`. Never the sim or PyBullet, `cell.vision`, the drivers, the controller, the
workers or the benchmarks.
"""

from cell.planning.algorithm3 import PUSHING_CASES, Case, Path, classify, plan_path
from cell.planning.evaluate import Evaluation, evaluate_all, evaluate_pellet
from cell.planning.model import Obs, PlanParams
from cell.planning.occupancy import Occupancy, SectionState, leaned_on_by, occupancy, supporters
from cell.planning.policy import PelletReport, pick_order_report, plan_next_pick
from cell.planning.sections import Footprint, SectionFrame, gripper_footprint, section_frame

__all__ = [
    "PUSHING_CASES", "Case", "Evaluation", "Footprint", "Obs", "Occupancy",
    "Path", "PelletReport", "PlanParams", "SectionFrame", "SectionState",
    "classify", "evaluate_all", "evaluate_pellet", "gripper_footprint",
    "leaned_on_by", "occupancy", "pick_order_report", "plan_next_pick", "plan_path",
    "section_frame", "supporters",
]
