"""Found cluster pellets refined against the blob's outline: sub-pixel pose from every free side.

The longest-edge heuristic (`cell.vision.cluster_search`) places each pellet from one
polygon edge and one end: the axis is that edge's direction, fitted to the contour along
one side, and a slant's inclination comes from a few candidates or from its contact with
the support. But a pellet in a cluster usually shows more of itself on the blob's outline
than the one edge: its other side, its free end, a slant's rounded lower cap. All pellets
are black, so the outline of the blob is exactly the outer boundary of the union of their
silhouettes; where a stretch of that outline lies on one pellet's predicted silhouette
(and on no other's), it measures that pellet's pose.

So each outline point is given to the pellet whose predicted outline it lies on, and
every lying pellet is fitted by Gauss–Newton to the signed distances of its points to
its predicted silhouette (a convex polygon, the hull of its projected rims), twice when
a slant is among them (the second time with the points given out again): position on
its plane and yaw for a
sleeping pellet, and the inclination too for a slant, whose lower end stays on the
table. Many points along two sides fix the axis far better than one edge's line fit,
and a slant's foreshortened length (its lower cap to its upper end) fixes its
inclination. A slant also rests on its support: one residual keeps its axis one
diameter from the support's axis (the cylinders touch), which holds the inclination
when the upper end hides in the blob. The fit keeps a slant above the slant boundary;
one it pulls down onto that floor is a pellet the outline says lies flat (kept a slant,
its pivot, the lower end, would put it a few millimetres off), so it is laid flat at its
centre and fitted again as sleeping.

Outline points are the centres of the mask's boundary pixels, and where they lie against
the true silhouette depends on the segmentation and the image: 0.3 px outside it on the
sim's renders (0.29–0.34 px for standing, sleeping and slant pellets alike, at the true
poses), 0.7 px inside it on anti-aliased drawings. Left in, that offset pulls a pellet
seen on one side only sideways and a slant's length (its inclination) off, so the fit
takes it out: the median signed distance of all the blob's evidence points, estimated
again after every step, one figure for the blob (its pellets share the segmentation and
the light).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from cell.pellet import SLANT_MIN
from cell.vision.camera import CameraModel
from cell.vision.cluster import PoseHypothesis, segment_distance
from cell.vision.geometry import axis_vector, edge_lines, silhouettes
from cell.vision.pose import PelletSpec

NEAR_PX = 2.5  # outline points this close to a pellet's predicted outline are its evidence
MAX_GROWTH_PX = 1.5  # the mask's outline lies at most this far off the silhouettes
ITERATIONS = 3
PROPOSAL_ITERATIONS = 3  # Gauss–Newton steps of a pellet's alternative poses (`refine_proposals`)
MIN_POINTS = 12  # fewer evidence points: the pellet is left as it is
MAX_STEP_PX = 3.0  # a step that moves the silhouette further is not a refinement
# the support contact counts as this many outline points: its gap is about as uncertain
# as a point's distance (the pellets' ±2 % size spread is 0.4 mm, half a pixel, of gap)
CONTACT_WEIGHT = 2.0
STOP_PX = 0.05  # a step that moves the silhouette less ends the fit
SLANT_FLOOR = SLANT_MIN + math.radians(0.5)  # a slant's fit keeps it this steep at least
SLANT_CEILING = math.radians(75.0)
FLOOR_TOL = math.radians(0.1)  # a slant fitted this near its floor wanted to lie flat


@dataclass(frozen=True)
class LyingPose:
    """A lying pellet: the table-plane point of its lower end (slant) or centre, yaw, inclination.

    `yaw` is the direction the axis rises (any direction for a sleeping pellet).
    """

    x: float
    y: float
    yaw: float
    inclination: float

    @classmethod
    def of(cls, center: np.ndarray, axis: np.ndarray, spec: PelletSpec) -> LyingPose:
        """From a centre and an axis (either sign)."""
        up = axis if axis[2] >= 0 else -axis
        th = math.asin(min(max(float(up[2]), -1.0), 1.0))
        low = center - up * spec.length / 2 if th > 0 else center
        return cls(float(low[0]), float(low[1]), math.atan2(up[1], up[0]), th)

    def center_axis(self, spec: PelletSpec) -> tuple[np.ndarray, np.ndarray]:
        """Centre and unit (rising) axis in the world; the lower end rests on the table."""
        a = axis_vector(self.yaw, self.inclination)
        r = spec.diameter / 2
        if self.inclination <= 0:
            return np.array([self.x, self.y, r]), a
        low = np.array([self.x, self.y, r * math.cos(self.inclination)])
        return low + a * spec.length / 2, a

    def moved(self, delta: np.ndarray) -> LyingPose:
        """This pose plus a step (dx, dy, dyaw[, dinclination])."""
        th = self.inclination + (float(delta[3]) if len(delta) > 3 else 0.0)
        return LyingPose(self.x + float(delta[0]), self.y + float(delta[1]),
                         self.yaw + float(delta[2]), th)


def evidence(outline: np.ndarray, polys: list[np.ndarray],
             near: float = NEAR_PX) -> tuple[np.ndarray, np.ndarray]:
    """Which pellet (index, or −1) each outline point measures: the one whose outline it is on.

    A point counts for the pellet whose predicted outline is within `near` pixels, when no
    other pellet's is (where two silhouettes meet, the blob's outline belongs to neither
    alone) and it lies inside no other silhouette. Returns the owners and each point's
    signed distance to its owner's silhouette (positive outside).
    """
    n = len(outline)
    if not polys or not n:
        return np.full(n, -1), np.zeros(n)
    sd = _signed_distances(outline, polys, near)
    near_k = np.abs(sd) < near
    owner = np.argmin(np.abs(sd), axis=0)
    alone = near_k.sum(axis=0) == 1
    buried = (sd < -near).sum(axis=0) > 0
    return np.where(alone & ~buried, owner, -1), sd[owner, np.arange(n)]


def _signed_distances(outline: np.ndarray, polys: list[np.ndarray], near: float) -> np.ndarray:
    """Signed distances (polygons × points) of outline points to convex silhouettes.

    Positive outside; inf for the points beyond `near` of a silhouette's box.
    """
    sd = np.full((len(polys), len(outline)), np.inf)
    if not polys:
        return sd
    nrm, off = edge_lines(polys)
    for k, poly in enumerate(polys):  # only the points near each silhouette's box
        lo, hi = poly.min(axis=0) - near, poly.max(axis=0) + near
        sel = np.flatnonzero(np.all((outline >= lo) & (outline <= hi), axis=1))
        if len(sel):
            sd[k, sel] = (outline[sel] @ nrm[k].T - off[k]).max(axis=1)
    return sd


def _center_axes(spec: PelletSpec, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`LyingPose.center_axis` of many poses (N, 4: x, y, yaw, inclination) at once."""
    x, y, yaw, th = poses.T
    ct, st = np.cos(th), np.sin(th)
    axis, center = np.empty((len(poses), 3)), np.empty((len(poses), 3))  # np.c_ costs more
    axis[:, 0], axis[:, 1], axis[:, 2] = ct * np.cos(yaw), ct * np.sin(yaw), st
    half = np.where(th > 0, spec.length / 2, 0.0)  # a slant's pivot is its lower end
    center[:, 0], center[:, 1] = x + axis[:, 0] * half, y + axis[:, 1] * half
    center[:, 2] = np.where(th > 0, spec.diameter / 2 * ct + st * half, spec.diameter / 2)
    return center, axis


def _contact_gaps(spec: PelletSpec, poses: np.ndarray,
                  support: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Distances between slants' axes (poses (N, 4)) and their support's, minus a diameter (m)."""
    c, a = _center_axes(spec, poses)
    return _gaps_of(spec, c, a, support)


def _gaps_of(spec: PelletSpec, c: np.ndarray, a: np.ndarray,
             support: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """`_contact_gaps` of slants given by their centres and axes (N, 3 each)."""
    half = spec.length / 2
    s0, s1 = support[0] - support[1] * half, support[0] + support[1] * half
    dist, _, _ = segment_distance(c - a * half, c + a * half, s0, s1)
    return np.asarray(dist - spec.diameter)


def _median(values: np.ndarray) -> float:
    """np.median of a 1-D sample (the same figure, NaN aside), by partition: eight times quicker.

    The mask's growth is estimated again after every Gauss–Newton step, on a few hundred
    points, where np.median's own overhead is most of its time.
    """
    n = len(values)
    k = n // 2
    if n == 0 or not np.isfinite(values).all():
        return float(np.median(values))
    if n % 2:
        return float(np.partition(values, k)[k])
    lo, hi = np.partition(values, (k - 1, k))[k - 1 : k + 1].tolist()
    return float((lo + hi) / 2)


def _huber(r: np.ndarray) -> float:
    a = np.abs(r)  # beyond 1 px: a stray point does not pull the fit
    return float(np.where(a < 1.0, 0.5 * a * a, a - 0.5).sum())


@dataclass
class _Fit:
    """One pellet's Gauss–Newton state: pose, outline points, support, residuals, Jacobian."""

    pose: LyingPose
    points: np.ndarray
    support: tuple[np.ndarray, np.ndarray] | None
    r: np.ndarray = field(default_factory=lambda: np.zeros(0))
    J: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    active: bool = True
    # the pivot's image motion: px per m on the table (2×2), px per rad of yaw about it
    # (2×2, on offsets from it), and where it was (pixel, table point) when they were made
    motion: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] = (
        np.eye(2), np.zeros((2, 2)), np.zeros(2), np.zeros(2))

    @property
    def slant(self) -> bool:
        return self.pose.inclination > 0


_STEPS = np.array([2e-4, 2e-4, 2e-3, 3e-3])  # m, m, rad, rad: the numeric Jacobian's steps


_R90 = np.array([[0.0, -1.0], [1.0, 0.0]])


def _evaluate(cam: CameraModel, spec: PelletSpec, fits: list[_Fit], poses: list[LyingPose],
              growth: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Residuals and Jacobians of many pellets at given poses, all projected at once.

    Residual rows: the signed distances of the pellet's outline points to its predicted
    silhouette, less the mask's `growth` (px), then for a slant with a support the contact
    gap in pixels, × √`CONTACT_WEIGHT`. A point's distance changes as the silhouette's
    edge nearest it moves along that edge's normal, so the columns of the moves on the
    table (x, y, yaw) come from the image motion of the pellet's pivot (the local 2×2
    Jacobian of the projection there, a rotation about it for yaw) without projecting
    the pellet again; only the inclination, which changes the silhouette's shape, is
    projected once more (a numeric derivative).
    """
    f_px = cam.focal() / max(cam.center[2], 1e-6)
    rows: list[tuple[float, ...]] = []  # each pose, and a slant's again tilted a step
    for fit, pose in zip(fits, poses, strict=True):
        rows.append((pose.x, pose.y, pose.yaw, pose.inclination))
        if fit.slant:
            rows.append((pose.x, pose.y, pose.yaw, pose.inclination + _STEPS[3]))
    drawn = len(rows)
    contact_at = []  # where a slant's contact poses (its own, then each moved a step) begin
    for fit, pose in zip(fits, poses, strict=True):
        contact_at.append(len(rows))
        if fit.slant and fit.support is not None:
            p = (pose.x, pose.y, pose.yaw, pose.inclination)
            rows.append(p)
            rows += [tuple(v + step if i == j else v for j, v in enumerate(p))
                     for i, step in enumerate(_STEPS.tolist())]
    centers, axes = _center_axes(spec, np.array(rows))  # row by row: one call for them all
    nrm, off = edge_lines(silhouettes(cam, centers[:drawn], axes[:drawn], spec.diameter,
                                      spec.length))
    out, at = [], 0
    for fit, pose, c0 in zip(fits, poses, contact_at, strict=True):
        k = 2 if fit.slant else 1
        n_, s_ = nrm[at : at + k], off[at : at + k]  # matmul: far quicker than einsum here
        d = (fit.points @ n_.reshape(-1, 2).T).reshape(len(fit.points), *s_.shape) - s_
        edge = d[:, 0].argmax(axis=1)
        r = d[:, 0][np.arange(len(fit.points)), edge] - growth
        normal = n_[0][edge]
        M, S, px0, xy0 = fit.motion  # the pivot's image motion (fixed over a fit's small steps)
        pivot = px0 + M @ (np.array([pose.x, pose.y]) - xy0)
        swirl = (fit.points - pivot) @ S.T  # px per rad of yaw
        cols = [-(normal @ M[:, 0]), -(normal @ M[:, 1]), -(normal * swirl).sum(axis=1)]
        if fit.slant:
            cols.append((d[:, 1].max(axis=1) - growth - r) / _STEPS[3])
        J = np.stack(cols, axis=1)
        if fit.slant and fit.support is not None:
            moved = slice(c0, c0 + 5)
            gap = math.sqrt(CONTACT_WEIGHT) * f_px * _gaps_of(spec, centers[moved], axes[moved],
                                                               fit.support)
            r = np.append(r, gap[0])
            J = np.vstack([J, (gap[1:] - gap[0]) / _STEPS])
        out.append((r, J))
        at += k
    return out


def _motions(cam: CameraModel, spec: PelletSpec, fits: list[_Fit]) -> None:
    """Each fit's pivot image motion (`_Fit.motion`), all pivots projected at once.

    The pivot is a slant's lower end centre or a sleeping pellet's centre; moving the
    pellet on the table moves its image by the projection's local 2×2 Jacobian there, and
    turning it about the pivot turns its image about the pivot's pixel by M·R90·M⁻¹.
    """
    r = spec.diameter / 2
    piv = np.array([[f.pose.x, f.pose.y, r * math.cos(f.pose.inclination)] for f in fits])
    eps, m = _STEPS[0], len(fits)
    img = cam.project(np.vstack([piv, piv + [eps, 0.0, 0.0], piv + [0.0, eps, 0.0]]))
    for i, fit in enumerate(fits):
        M = np.stack([img[m + i] - img[i], img[2 * m + i] - img[i]], axis=1) / eps
        fit.motion = (M, M @ _R90 @ np.linalg.inv(M), img[i], piv[i, :2])


def _regrow(fits: list[_Fit], growth: float) -> float:
    """The mask's growth again, from all the pellets' outline residuals at their poses now.

    The median signed distance of every outline point to its pellet's silhouette; each
    pellet's residuals are shifted to the new figure (its Jacobian does not change).
    """
    sd = np.concatenate([f.r[: len(f.points)] for f in fits]) + growth
    new = min(max(_median(sd), -MAX_GROWTH_PX), MAX_GROWTH_PX)
    for f in fits:
        f.r = f.r.copy()
        f.r[: len(f.points)] += growth - new
    return new


def fit_poses(
    cam: CameraModel,
    spec: PelletSpec,
    fits: list[_Fit],
    growth: float = 0.0,
    iterations: int = ITERATIONS,
) -> list[LyingPose]:
    """Lying pellets fitted to their outline points together (damped Gauss–Newton, Huber).

    The pellets' points are disjoint, so each has its own small normal equations; they
    are only projected together. Sleeping pellets move on the table and turn; slant ones
    also tilt, kept above the slant boundary. A step that does not lower a pellet's cost
    is undone and ends that pellet's fit. `growth` is where to start how far (px) the
    outline points lie outside the true silhouettes; it is estimated again after every
    step (`_regrow`), the pellets' common nuisance parameter.
    """
    lo_th, hi_th = SLANT_FLOOR, SLANT_CEILING
    _motions(cam, spec, fits)
    for fit, (r, J) in zip(fits, _evaluate(cam, spec, fits, [f.pose for f in fits], growth),
                           strict=True):
        fit.r, fit.J = r, J
    growth = _regrow(fits, growth)
    for _ in range(iterations):
        todo = [f for f in fits if f.active]
        if not todo:
            break
        trial, moves = [], []
        for fit in todo:
            w = 1.0 / np.maximum(np.abs(fit.r), 1.0)
            A = fit.J.T @ (fit.J * w[:, None])
            A += np.diag(np.diag(A)) * 1e-3 + np.eye(len(A)) * 1e-9
            delta = -np.linalg.solve(A, fit.J.T @ (w * fit.r))
            move = float(np.abs(fit.J[: len(fit.points)] @ delta).max())
            if move > MAX_STEP_PX:
                delta *= MAX_STEP_PX / move
            new = fit.pose.moved(delta)
            if fit.slant:
                new = replace(new, inclination=min(max(new.inclination, lo_th), hi_th))
            trial.append(new)
            moves.append(move)
        for fit, new, move, (r, J) in zip(todo, trial, moves,
                                          _evaluate(cam, spec, todo, trial, growth), strict=True):
            if _huber(r) >= _huber(fit.r):
                fit.active = False
                continue
            fit.pose, fit.r, fit.J = new, r, J
            fit.active = move >= STOP_PX
        growth = _regrow(fits, growth)
    return [f.pose for f in fits]


def refine_cluster(
    cam: CameraModel,
    spec: PelletSpec,
    outline: np.ndarray,
    hyps: list[PoseHypothesis],
    rounds: int = 2,
) -> list[PoseHypothesis]:
    """The found pellets of one blob refined against its outline (frame pixels).

    Each round gives every outline point to the pellet whose predicted outline it lies
    on (`evidence`), then fits the lying pellets to their points. Standing pellets keep
    their pose (their Hough circle and outline alignment fix them) but their silhouettes
    still claim the outline around them. A slant leans on the flat pellet whose axis
    passes nearest its own.
    """
    out = list(hyps)
    if not any(h.state == "lying" and h.inclination >= SLANT_MIN for h in hyps):
        rounds = 1  # flat pellets' silhouettes keep their shape: their points hardly change
    flattened = False
    for round_ in range(rounds + 1):
        if round_ == rounds and not flattened:
            break  # one more round only for a slant laid flat in the last
        polys = silhouettes(cam, np.array([h.center for h in out]),
                            np.array([h.axis for h in out]), spec.diameter, spec.length)
        owner, sd = evidence(outline, polys)
        if not np.any(owner >= 0):
            break
        # how far the mask's outline lies outside the silhouettes: the segmentation's, shared
        growth = min(max(_median(sd[owner >= 0]), -MAX_GROWTH_PX), MAX_GROWTH_PX)
        index, fits = [], []
        for k, h in enumerate(out):
            pts = outline[owner == k]
            if h.state != "lying" or len(pts) < MIN_POINTS:
                continue
            pose = LyingPose.of(h.center, h.axis, spec)
            if h.inclination < SLANT_MIN:
                pose = LyingPose(float(h.center[0]), float(h.center[1]), pose.yaw, 0.0)
            support = _support(spec, pose, k, out) if pose.inclination > 0 else None
            index.append(k)
            fits.append(_Fit(pose, pts, support))
        if not fits:
            break
        flattened = False
        for k, new in zip(index, fit_poses(cam, spec, fits, growth), strict=True):
            if 0 < new.inclination <= SLANT_FLOOR + FLOOR_TOL:
                # the outline pulled it below the slant boundary, where the fit stops it: it
                # lies flat (its centre where the slant's was), fitted so in the next round
                c, _ = new.center_axis(spec)
                new = LyingPose(float(c[0]), float(c[1]), new.yaw, 0.0)
                flattened = True
            c, a = new.center_axis(spec)
            slant = new.inclination > 0
            out[k] = replace(out[k], center=c, axis=a, inclination=new.inclination,
                             rise_yaw=new.yaw if slant else None)
    return out


def refine_proposals(
    cam: CameraModel,
    spec: PelletSpec,
    outline: np.ndarray,
    others: list[PoseHypothesis],
    proposals: list[PoseHypothesis],
    iterations: int = PROPOSAL_ITERATIONS,
) -> list[PoseHypothesis]:
    """Alternative poses of one lying pellet, each refined against the outline beside `others`.

    The proposals are alternatives for the same pellet (lying flat, or a slant), so each
    gets the outline points that lie on its own predicted outline and on none of the other
    pellets' (nor inside one); all are fitted at once (`fit_poses`, a few steps: enough to
    turn a slant registered to an edge its neighbours broke up onto its own sides). A
    proposal with too few points comes back as it was. A slant leans on the flat pellet
    among `others` nearest it.
    """
    if not proposals:
        return []
    centers = np.array([h.center for h in [*others, *proposals]])
    axes = np.array([h.axis for h in [*others, *proposals]])
    sd = _signed_distances(outline, silhouettes(cam, centers, axes, spec.diameter, spec.length),
                           NEAR_PX)
    fixed, mine = sd[: len(others)], sd[len(others) :]
    free = ~np.any(np.abs(fixed) < NEAR_PX, axis=0) & ~np.any(fixed < -NEAR_PX, axis=0)
    index, fits, own = [], [], []
    for k, h in enumerate(proposals):
        sel = free & (np.abs(mine[k]) < NEAR_PX)
        if h.state != "lying" or np.count_nonzero(sel) < MIN_POINTS:
            continue
        pose = LyingPose.of(h.center, h.axis, spec)
        if h.inclination < SLANT_MIN:
            pose = LyingPose(float(h.center[0]), float(h.center[1]), pose.yaw, 0.0)
        support = _support(spec, pose, -1, others) if pose.inclination > 0 else None
        index.append(k)
        fits.append(_Fit(pose, outline[sel], support))
        own.append(mine[k][sel])
    out = list(proposals)
    if not fits:
        return out
    growth = min(max(_median(np.concatenate(own)), -MAX_GROWTH_PX), MAX_GROWTH_PX)
    for k, new in zip(index, fit_poses(cam, spec, fits, growth, iterations), strict=True):
        c, a = new.center_axis(spec)
        slant = new.inclination > 0
        out[k] = replace(out[k], center=c, axis=a, inclination=new.inclination,
                         rise_yaw=new.yaw if slant else None)
    return out


def _support(spec: PelletSpec, pose: LyingPose, k: int,
             hyps: list[PoseHypothesis]) -> tuple[np.ndarray, np.ndarray] | None:
    """(centre, axis) of the flat pellet a slant leans on: the nearest, within a diameter."""
    best, gap = None, spec.diameter
    for j, o in enumerate(hyps):
        if j == k or o.state != "lying" or o.inclination >= SLANT_MIN:
            continue
        p = np.array([[pose.x, pose.y, pose.yaw, pose.inclination]])
        g = abs(float(_contact_gaps(spec, p, (o.center, o.axis))[0]))
        if g < gap:
            best, gap = (o.center, o.axis), g
    return best
