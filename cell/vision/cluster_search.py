"""Pellets in a cluster blob by the longest-edge heuristic (paper §3.2, Algorithm 2).

Hypothesise and verify, one pellet at a time:

1.–3. Proposals (`cell.vision.cluster_propose`): the longest edges of the unexplained
   mask's polygon, each end of each proposing a sleeping pellet and slant ones by the
   two-stage centre, registered in the world; Hough circles proposing standing pellets.
4. Verification (`cell.vision.cluster_view`): each proposal's cylinder silhouette is
   scored against the mask, in pixels it explains and pixels it contradicts; a slant
   must lean on something and explain clearly more than lying flat.
5. The best hypothesis is kept, its silhouette removed from the mask, and the search
   repeats until what is left is too small or nothing explains it.
6. Search again. Greedy coverage has one blind spot: inside a blob nearly every proposal
   lies wholly in the mask, so a silhouette straddling two pellets (its side along one's,
   its end along the other's) covers as much as either, and a slant's foreshortened
   silhouette covers less. Kept, the straddler leaves pieces no pellet explains. So when
   the consistent result (below) leaves much of the blob unexplained (`RETRY_LEFT`), the
   search is run again from its closest call, keeping at that step another pellet than it
   did (`ALTERNATIVES`; a slant need not beat lying flat there); the new search's own close
   calls join those still to try, and the result that explains the blob best is kept. Only
   in small blobs (`BRANCH_PELLETS`), and for a few times the first search's steps
   (`BRANCH_STEPS`): in a pile of many, what is left is mostly pellets buried under
   others, which no other choice uncovers, and every search again costs the rest of one.

Then the found pellets are made physically consistent (`cell.vision.cluster_settle`):
overlapping lying pellets rest one on the other, a slant touches its support, and the
image's occluding outline says which is on top.
A standing pellet's silhouette is about half a lying one's, so the greedy order (biggest
gain first) may keep a lying pellet straddling one and its neighbour, in blobs of any
size (the search again runs in small ones only). So a Hough circle whose standing
silhouette runs mostly on the blob's outline, and which a lying pellet covers, is tried
as a standing pellet, the rest of that pellet found again and the blob settled again;
kept if it explains the blob better (`_stand_up`).
In a blob of more pellets than the search again takes, the greedy order's mistakes are
local, and each pair of neighbouring pellets is found again with the others fixed
instead (`_regroup`): a straddler and the wrong pellet beside it give way to the two
true ones, a swapped pair to the right order, when the blob is explained clearly better.
Last, every lying pellet is refined against the blob's outline where that outline is
its own (`cell.vision.refine`): one edge's side placed it, all its free sides and ends
measure it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from cell.pellet import SLANT_MIN  # below this inclination a lying pellet is sleeping
from cell.vision.camera import CameraModel
from cell.vision.cluster import PoseHypothesis
from cell.vision.cluster_propose import SLANT_MARGIN, UP, ClusterView
from cell.vision.cluster_settle import settle
from cell.vision.cluster_view import MAX_OUTSIDE, Bookkeeping
from cell.vision.geometry import wrap_pi
from cell.vision.pose import Detection, PelletSpec
from cell.vision.refine import refine_cluster
from cell.vision.segmentation import Region

MIN_GAIN = 0.2  # × one pellet's image area: a weaker best hypothesis ends the search
RETRY_LEFT = 0.3  # × one pellet's area: a blob left this unexplained is searched again
ALTERNATIVES = 2  # hypotheses per step the search might have kept instead
BRANCH_STEPS = 5  # × the first search's steps: what all the searches again take, at most
BRANCH_PELLETS = 4  # a blob the search found more pellets in is not searched again
STAND_COVER = 0.6  # × a standing silhouette: a lying pellet covering this much straddles it
STAND_MARGIN = 0.05  # × one pellet's area: how much better a standing pellet must explain
STAND_FREE = 0.6  # share of its outline on the blob's: a standing pellet, not a raised end
REGROUP_FIRSTS = 2  # a pair found again: the search starts from each of its best this many
REGROUP_STEPS = 3  # ... and keeps at most this many pellets there
REGROUP_MARGIN = 0.05  # × one pellet's area: how much better the pair found again must explain
REGROUP_HOPELESS = 0.1  # × one pellet's area: a pair found again this much worse is not settled
REGROUP_TOUCH_PX = 2  # silhouettes closer than this are neighbours (a pair to find again)
SAME_TURN_DEG = 10.0  # two hypotheses closer in axis, place and tilt are one pellet
SAME_TILT_DEG = 20.0


@dataclass
class _Step:
    """One step of the greedy search: what was unexplained, the kept hypothesis, the ranking."""

    state: Bookkeeping  # remaining, explained, label before it
    pick: PoseHypothesis
    ranked: list[PoseHypothesis]  # the step's hypotheses inside the blob, best first


def search(
    view: ClusterView, limit: int, first: PoseHypothesis | None = None
) -> list[_Step]:
    """The greedy search from the view's state: the best hypothesis kept, removed, again.

    `first`, a hypothesis of the view's state, is kept first whatever the ranking says.
    Ends when what is left is too small or its best hypothesis explains too little.
    """
    steps: list[_Step] = []
    for _ in range(limit):
        if np.count_nonzero(view.remaining) < 0.35 * view.single:
            break
        state = view.snapshot()
        hyp, ranked = (first, []) if first is not None else view.ranked()
        first = None
        if hyp is None or hyp.gain < MIN_GAIN * view.single:
            break
        steps.append(_Step(state, hyp, ranked))
        view.remove(hyp)
    return steps


def alternatives(view: ClusterView, steps: list[_Step]) -> list[tuple[int, PoseHypothesis]]:
    """(step, hypothesis) the search might have kept instead, the closest calls first.

    At each step, the best `ALTERNATIVES` hypotheses other than the kept one, each a
    different pellet from it and from one another (`_same`); a slant among them must
    lean on something, but need not beat lying flat.
    """
    out: list[tuple[float, int, PoseHypothesis]] = []
    for k, step in enumerate(steps):
        taken = [step.pick]
        for h in step.ranked:
            if len(taken) > ALTERNATIVES or h.gain < MIN_GAIN * view.single:
                break
            if any(_same(view, h, t) for t in taken):
                continue
            if h.state == "lying" and h.inclination > 0 and not view.supported(h):
                continue
            taken.append(h)
            out.append((step.pick.gain - h.gain, k, h))
    out.sort(key=lambda o: o[0])
    return [(k, h) for _, k, h in out]


def _same(view: ClusterView, a: PoseHypothesis, b: PoseHypothesis) -> bool:
    """Whether two hypotheses are about the same pellet: place, axis and inclination."""
    if a.state != b.state:
        return False
    pa, pb = view.cam.project(np.vstack([a.center, b.center]))
    turn = abs(wrap_pi(math.atan2(a.axis[1], a.axis[0]) - math.atan2(b.axis[1], b.axis[0])))
    turn = min(turn, math.pi - turn)  # an axis either way round
    return bool(np.hypot(*(pa - pb)) < 0.5 * view.radius_px
                and turn < math.radians(SAME_TURN_DEG)
                and abs(a.inclination - b.inclination) < math.radians(SAME_TILT_DEG))


def cluster_poses(
    gray: np.ndarray, region: Region, cam: CameraModel, spec: PelletSpec, max_pellets: int = 12
) -> list[Detection]:
    """Pellets in a cluster region by the longest-edge heuristic, one after another.

    Pure function of the frame's grey image, the region, the camera and the pellet size;
    see the module docstring for the formulation. At most `max_pellets` are found.
    """
    view = ClusterView(gray, region, cam, spec)
    max_pellets = max(max_pellets, math.ceil(2 * np.count_nonzero(view.mask) / view.single))
    steps = search(view, max_pellets)
    settled = settle(view, [s.pick for s in steps])
    if len(steps) <= BRANCH_PELLETS:
        settled = _search_again(view, steps, settled, max_pellets)
    settled = _stand_up(view, settled)
    if len(steps) > BRANCH_PELLETS:
        settled = _regroup(view, settled)
    if settled:
        settled = refine_cluster(cam, spec, view.frame_outline(), settled)
    return [view.detection(h) for h in settled]


def _search_again(
    view: ClusterView, steps: list[_Step], settled: list[PoseHypothesis], max_pellets: int
) -> list[PoseHypothesis]:
    """The settled pellets, or those of a search again that explain the blob better.

    While more than `RETRY_LEFT` of the blob is left unexplained, the closest call of all
    searches so far (`alternatives`: a straddler kept where a slant nearly won) is taken
    the other way and the search goes on from there; its own close calls join the queue.
    All the searches again take at most `BRANCH_STEPS` × as many steps as the first.
    """
    left = view.unexplained(settled)
    if left <= RETRY_LEFT * view.single:
        return settled
    queue = [(steps[k].pick.gain - alt.gain, k, alt, steps)
             for k, alt in alternatives(view, steps)]
    budget = BRANCH_STEPS * len(steps)
    while queue and budget > 0 and left > RETRY_LEFT * view.single:
        queue.sort(key=lambda q: q[0])
        _, k, alt, path = queue.pop(0)
        view.restore(path[k].state)
        tail = search(view, max_pellets - k, first=alt)
        budget -= len(tail)
        trial = settle(view, [s.pick for s in path[:k] + tail])
        trial_left = view.unexplained(trial)
        if trial_left < left:
            settled, left = trial, trial_left
        queue += [(tail[j].pick.gain - a.gain, k + j, a, path[:k] + tail)
                  for j, a in alternatives(view, tail)]
    return settled

def _stand_up(view: ClusterView, settled: list[PoseHypothesis]) -> list[PoseHypothesis]:
    """The settled pellets, or with a standing pellet where a lying one straddles its circle.

    A standing pellet's silhouette is about half a lying one's, so beside another pellet
    the greedy order prefers a lying pellet across both (its end round the standing
    pellet's top face, its sides along the other's) to either. For each Hough circle no
    standing pellet was kept at, whose standing silhouette runs mostly on the blob's
    outline (`STAND_FREE`: a slant's raised end face, the other circle Hough finds, lies
    against the rest of its own pellet), each lying pellet covering most of that
    silhouette (`STAND_COVER`) is replaced by the standing pellet and the best pellet for
    what that leaves, and the blob settled again; kept when it explains the blob better
    (`STAND_MARGIN`).
    """
    best, best_left = settled, view.unexplained(settled)
    for k in range(len(view.circles)):
        for center, poly in view.standing_at(k):
            stand = view.score(PoseHypothesis("standing", center, UP, math.pi / 2), poly)
            if stand.inside < 1 - MAX_OUTSIDE or view.free_share(poly) < STAND_FREE:
                continue
            px = view.raster(stand)
            area = max(int(np.count_nonzero(px)), 1)
            if any(h.state == "standing" and np.count_nonzero(view.raster(h) & px) > 0.5 * area
                   for h in best):
                continue
            over = [j for j, h in enumerate(best) if h.state == "lying"
                    and np.count_nonzero(view.raster(h) & px) >= STAND_COVER * area]
            for j in over:
                keep = [h for i, h in enumerate(best) if i != j] + [stand]
                view.start_from(keep)
                again = view.best()
                trial = settle(view, keep + ([again] if again is not None else []))
                trial_left = view.unexplained(trial)
                if trial_left < best_left - STAND_MARGIN * view.single:
                    best, best_left = trial, trial_left
                    break
    return best


def story_cost(view: ClusterView, hyps: list[PoseHypothesis]) -> float:
    """What a set of pellets leaves unexplained of the blob, a slant counting `SLANT_MARGIN`.

    The blob pixels no pellet covers + 2 × pellet pixels outside the blob (`unexplained`),
    and for each slant the margin it must win by everywhere else: lying flat is the
    simpler story.
    """
    slants = sum(1 for h in hyps if h.state == "lying" and h.inclination >= SLANT_MIN)
    return view.unexplained(hyps) + SLANT_MARGIN * view.single * slants


def _regroup(view: ClusterView, found: list[PoseHypothesis]) -> list[PoseHypothesis]:
    """The found pellets, with pairs of neighbours found again where that explains the blob better.

    In a blob of many pellets the search again does not run, and the greedy order's
    mistakes are local: two touching pellets taken as one straddling both and a wrong
    other, or which of them lies on the other swapped. The true pellets explain such a
    blob better (19 of the 20 blobs found in the wrong states on the dense frames of
    seeds 0–29), but a greedy search from its first choice does not reach them. So
    each pair of neighbours is taken out, the others fixed, and the search run on what
    they leave from each of its best first picks (`REGROUP_FIRSTS`); the pellets it finds
    are settled with those they touch, and the result is kept when its `story_cost` is
    clearly lower (`REGROUP_MARGIN`). Each pair is tried once, a kept result's new pairs
    too.
    """
    cost = story_cost(view, found)
    tried: set[bytes] = set()
    for _ in range(len(found)):
        better = _regroup_pair(view, found, cost, tried)
        if better is None:
            break
        found, cost = better
    return found


def _regroup_pair(
    view: ClusterView, found: list[PoseHypothesis], cost: float, tried: set[bytes]
) -> tuple[list[PoseHypothesis], float] | None:
    """The first untried pair of neighbours that, found again, explains the blob better."""
    size = 2 * REGROUP_TOUCH_PX + 1
    kernel = np.ones((size, size), np.uint8)
    grown = [cv2.dilate(view.raster(h).view(np.uint8), kernel) > 0 for h in found]
    for k in range(len(found)):
        for j in range(k + 1, len(found)):
            key = b"".join(h.center.tobytes() + h.axis.tobytes() for h in (found[k], found[j]))
            if key in tried or not np.any(grown[k] & grown[j]):
                continue
            tried.add(key)
            others = [h for i, h in enumerate(found) if i not in (k, j)]
            view.fix(view.covered(others))
            start = view.snapshot()
            freed = cv2.dilate((view.raster(found[k]) | view.raster(found[j])).view(np.uint8),
                               np.ones((9, 9), np.uint8)) > 0
            best, best_cost = None, cost - REGROUP_MARGIN * view.single
            for first in _firsts(view):
                view.restore(start)
                tail = others + [s.pick for s in search(view, REGROUP_STEPS, first=first)]
                if story_cost(view, tail) > cost + REGROUP_HOPELESS * view.single:
                    continue  # settling it hardly ever makes up for that much
                trial = settle(view, tail, near=freed)
                trial_cost = story_cost(view, trial)
                if trial_cost < best_cost:
                    best, best_cost = trial, trial_cost
            if best is not None:
                return best, best_cost
    return None


def _firsts(view: ClusterView) -> list[PoseHypothesis]:
    """The best `REGROUP_FIRSTS` hypotheses of what is unexplained, each a different pellet."""
    out: list[PoseHypothesis] = []
    for h in view.ranked()[1]:
        if len(out) >= REGROUP_FIRSTS or h.gain < MIN_GAIN * view.single:
            break
        if not any(_same(view, h, o) for o in out):
            out.append(h)
    return out
