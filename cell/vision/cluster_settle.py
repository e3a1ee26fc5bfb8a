"""The pellets found in a cluster made physically consistent (paper §3.2, beyond Algorithm 2).

The greedy search keeps one pellet at a time, each judged against what the earlier ones
left, so it can keep a story no pile could hold: two lying pellets whose silhouettes
overlap cannot both lie flat, so one rests on the other, and a slant resting on a
sleeping pellet touches it: its axis passes one diameter from the support's axis, which
fixes its inclination far better than its silhouette does (`settle`). But its axis is
still the edge's it was registered to, a few degrees off where its support breaks that
edge up, and then it may explain less than lying flat from the same end: so when the two
come close (`CLOSE_CALL`), both are first refined against the outline
(`cell.vision.refine`), and the flat one must still lose by the slant's margin.

Which of two overlapping pellets is on top the union of two black silhouettes hardly
says, but the image does: the upper pellet's outline runs on across the lower one as a
brightness step (`order_pairs`).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from cell.pellet import SLANT_MIN  # below this inclination a lying pellet is sleeping
from cell.vision.cluster import PoseHypothesis, edge_support, occlusion_edges
from cell.vision.cluster_propose import SLANT_MARGIN, ClusterView
from cell.vision.cluster_view import MAX_OUTSIDE, OUTSIDE_WEIGHT
from cell.vision.refine import refine_proposals

ORDER_EVIDENCE = 1.2  # × the brightness step: what the swapped pair's occluding outline shows
ORDER_MARGIN = 0.05  # × one pellet's area: how much worse the swapped pair may explain the blob
CLOSE_CALL = 0.1  # × one pellet's area: a slant and a flat offer this close are refined
CONFLICT = 0.1  # × one pellet's area: two flat pellets' silhouettes overlap no more


def settle(
    view: ClusterView, hyps: list[PoseHypothesis], near: np.ndarray | None = None
) -> list[PoseHypothesis]:
    """Make the found pellets physically consistent, each against all the others.

    Two lying pellets whose silhouettes overlap cannot both lie flat: one leans on the
    other. So each slant, and each flat pellet that overlaps another flat one, is
    found again with the others fixed (which also undoes the greedy order's mistakes),
    and offered as flat (unless that overlaps a flat pellet) and as a slant resting on
    each flat pellet it overlaps (`contact`). The offer that best explains what the
    others leave of the blob is kept; lying flat wins unless a slant explains clearly
    more (`SLANT_MARGIN`). Uses the view's bookkeeping: `restore` it to search again.
    With `near` (a crop mask), only the pellets reaching into it are found again: the
    rest were settled among themselves already.
    """
    hyps = list(hyps)
    for _ in range(2):
        changed = False
        masks = [view.raster(h) for h in hyps]
        for k, h in enumerate(hyps):
            if near is not None and not np.any(masks[k] & near):
                continue
            top = _resettle(view, k, hyps, masks)
            if top is not None and (
                top.state != h.state
                or np.linalg.norm(top.center - h.center) > 1e-4
                or abs(top.inclination - h.inclination) > 0.01
            ):
                hyps[k], masks[k], changed = top, view.raster(top), True
        if not changed:
            break
    return order_pairs(view, hyps)


def order_pairs(view: ClusterView, hyps: list[PoseHypothesis]) -> list[PoseHypothesis]:
    """Which of two overlapping pellets lies on the other, by the edge the upper one shows.

    The union of two black silhouettes hardly says which pellet is on top, but the
    image does: the upper pellet's outline runs on across the lower one as a brightness
    step (`occlusion_edges`). For each slant resting on a flat pellet, the swapped pair
    (the slant laid flat from its end, the flat one resting on it, `contact`) is tried;
    it is taken when its occluding outline shows a clearly stronger step
    (`ORDER_EVIDENCE` ×) and it explains the blob about as well (`ORDER_MARGIN`).
    """
    out = list(hyps)
    lying = [h.state == "lying" and h.end is not None for h in out]
    slants = [ok and h.inclination >= SLANT_MIN for ok, h in zip(lying, out, strict=True)]
    if not any(slants) or sum(lying) < 2:
        return out
    edges: np.ndarray | None = None
    masks = [view.raster(h) for h in out]
    for k in range(len(out)):
        s = out[k]
        if s.state != "lying" or s.inclination < SLANT_MIN or s.end is None:
            continue
        for j in range(len(out)):
            f = out[j]
            if (j == k or f.state != "lying" or f.inclination >= SLANT_MIN or f.end is None
                    or np.count_nonzero(masks[k] & masks[j]) < CONFLICT * view.single):
                continue
            if edges is None:
                edges = occlusion_edges(view.gray_crop(), view.mask)
            swapped = _swap(view, k, j, out, masks)
            if swapped is None:
                continue
            s2, f2 = swapped
            now, n_now = edge_support(edges, view.poly(s), masks[j])
            then, n_then = edge_support(edges, view.poly(f2), view.raster(s2))
            if n_then < 0.5 * view.radius_px or then < ORDER_EVIDENCE * now:
                continue
            gain_now = _pair_gain(view, out, masks, k, j, s, f)
            gain_then = _pair_gain(view, out, masks, k, j, s2, f2)
            if gain_then >= gain_now - ORDER_MARGIN * view.single:
                out[k], out[j] = s2, f2
                masks[k], masks[j] = view.raster(s2), view.raster(f2)
                break
    return out


def _swap(
    view: ClusterView, k: int, j: int, hyps: list[PoseHypothesis], masks: list[np.ndarray]
) -> tuple[PoseHypothesis, PoseHypothesis] | None:
    """Slant k laid flat from its end, and flat pellet j resting on it (None if it can't)."""
    s, f = hyps[k], hyps[j]
    assert s.end is not None and f.end is not None
    flat = view.lying([(s.end, 0.0, True)])[0]
    mid = view.cam.project(f.center[None])[0] - view.off
    there = view.cam.project(flat.center[None])[0] - view.off
    lean = view.contact(f.end, bool((there - mid) @ f.end.d > 0), flat)
    if lean is None or lean.inside < 1 - MAX_OUTSIDE:
        return None
    return flat, lean


def _pair_gain(
    view: ClusterView, hyps: list[PoseHypothesis], masks: list[np.ndarray], k: int, j: int,
    a: PoseHypothesis, b: PoseHypothesis,
) -> float:
    """Blob pixels a and b (for k and j) cover beyond the others, − 2 × their pixels outside."""
    others = np.zeros(view.mask.shape, bool)
    for i, m in enumerate(masks):
        if i not in (k, j):
            others |= m
    both = view.raster(a) | view.raster(b)
    new = np.count_nonzero(both & view.mask & ~others)
    outside = np.count_nonzero(both & ~view.mask)
    return float(new - OUTSIDE_WEIGHT * outside)


def _flat_overlap(
    view: ClusterView, px: np.ndarray, k: int, hyps: list[PoseHypothesis],
    masks: list[np.ndarray],
) -> list[tuple[int, int]]:
    """(index, overlapping pixels) of the flat lying pellets other than k."""
    return [
        (j, int(np.count_nonzero(px & masks[j])))
        for j, o in enumerate(hyps)
        if j != k and o.state == "lying" and o.inclination < SLANT_MIN
    ]


def _resettle(
    view: ClusterView, k: int, hyps: list[PoseHypothesis], masks: list[np.ndarray]
) -> PoseHypothesis | None:
    """Pellet k again, consistent with the others; None to keep it as it is."""
    h = hyps[k]
    if h.state != "lying" or h.end is None:
        return None
    limit = CONFLICT * view.single
    if h.inclination < SLANT_MIN and all(
        v <= limit for _, v in _flat_overlap(view, masks[k], k, hyps, masks)
    ):
        return None  # a flat pellet with room to lie flat
    others = np.zeros(view.mask.shape, bool)
    for j, mk in enumerate(masks):
        if j != k:
            others |= mk
    view.fix(others)
    options = _offers(view, h, k, hyps, masks)
    if not any(o.inclination >= SLANT_MIN for o in options):
        # no support for it: find it again with the others fixed (a standing pellet the
        # greedy order took for a slant, a pellet it registered to the wrong edge)
        again = view.best()
        if again is not None and again.state == "standing":
            options.append(again)
        elif again is not None:
            options += _offers(view, again, k, hyps, masks)
    return max(_refined(view, options, k, hyps), key=lambda o: o.gain) if options else None


def _refined(
    view: ClusterView, options: list[PoseHypothesis], k: int, hyps: list[PoseHypothesis]
) -> list[PoseHypothesis]:
    """A close call between lying flat and a slant, both refined against the outline.

    Registered to one edge end, a slant's axis is that edge's; where neighbours break
    its sides up, it is a few degrees off and explains less than the flat pellet the
    same end proposes. When the best slant offer comes within `CLOSE_CALL` of the flat
    one, both are refined against the outline beside the others (`refine_proposals`)
    and scored again, the flat one still counting `SLANT_MARGIN` more.
    """
    flats = [o for o in options if o.inclination < SLANT_MIN]
    slants = [o for o in options if o.inclination >= SLANT_MIN]
    if not flats or not slants:
        return options
    flat, slant = max(flats, key=lambda o: o.gain), max(slants, key=lambda o: o.gain)
    if abs(flat.gain - slant.gain) > CLOSE_CALL * view.single:
        return options
    others = [h for j, h in enumerate(hyps) if j != k]
    ref = refine_proposals(view.cam, view.spec, view.frame_outline(), others,
                           [flat, slant])
    flat2, slant2 = (view.score(replace(h)) for h in ref)
    flat2.gain += SLANT_MARGIN * view.single
    return [*options, flat2, slant2]


def _offers(
    view: ClusterView, seed: PoseHypothesis, k: int, hyps: list[PoseHypothesis],
    masks: list[np.ndarray],
) -> list[PoseHypothesis]:
    """Pellet k from a lying seed's edge end: flat if it has room, resting on a support."""
    assert seed.end is not None
    options: list[PoseHypothesis] = []
    flat = seed if seed.inclination < SLANT_MIN else view.lying([(seed.end, 0.0, True)])[0]
    flat_px = view.raster(flat)
    for j, v in _flat_overlap(view, flat_px | view.raster(seed), k, hyps, masks):
        if v:
            # the support is under the upper part: beyond the middle, it rises away
            mid = view.cam.project(flat.center[None])[0] - view.off
            there = view.cam.project(hyps[j].center[None])[0] - view.off
            c = view.contact(seed.end, bool((there - mid) @ seed.end.d > 0), hyps[j])
            if c is not None and c.inside >= 1 - MAX_OUTSIDE:
                options.append(c)
    limit = CONFLICT * view.single
    if all(v <= limit for _, v in _flat_overlap(view, flat_px, k, hyps, masks)):
        flat = view.score(replace(flat))  # lying flat is the simpler story: a slant
        flat.gain += SLANT_MARGIN * view.single  # must beat it clearly
        options.append(flat)
    return options
