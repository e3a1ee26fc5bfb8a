"""Pellet pose on synthetic images: SVD of isolated blobs, and the cluster heuristic.

The cluster tests draw anti-aliased cylinder silhouettes seen by the sim's capture camera
(perspective and all) and run the real segmentation and Algorithm 2 on them.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from cell.vision.camera import CameraModel
from cell.vision.cluster import (
    align_to_outline,
    densify,
    register_to_edge,
    segment_distance,
    strip_extreme,
    strip_extremes,
)
from cell.vision.cluster_search import cluster_poses
from cell.vision.geometry import (
    axis_error,
    axis_vector,
    image_angle_to_yaw,
    silhouette,
    silhouettes,
)
from cell.vision.pipeline import pose_regions, segment_frame, single_area_px
from cell.vision.pose import Detection, PelletSpec, isolated_pose
from cell.vision.segmentation import segment
from sim.render import intrinsics, look_at

SUPERSAMPLE = 8


def _rectangle_image(centre: tuple[float, float], size: tuple[float, float], angle_deg: float,
                     seed: int) -> np.ndarray:
    """A dark anti-aliased rotated rectangle on a lit table (RGB8, 640×480, with noise)."""
    s = SUPERSAMPLE
    big = np.full((480 * s, 640 * s), 200, np.uint8)
    box = cv2.boxPoints((((centre[0] + 0.5) * s - 0.5, (centre[1] + 0.5) * s - 0.5),
                         (size[0] * s, size[1] * s), angle_deg))
    cv2.fillPoly(big, [np.round(box).astype(np.int32)], 12)
    grey = cv2.resize(big, (640, 480), interpolation=cv2.INTER_AREA).astype(np.float32)
    grey += np.random.default_rng(seed).normal(0, 1.5, grey.shape)
    grey = np.clip(grey, 0, 255).astype(np.uint8)
    return np.dstack([grey] * 3)


@pytest.mark.parametrize("angle_deg", [0.0, 17.0, 33.5, 61.0, 90.0, 118.0, 151.0, 172.5])
def test_svd_axis_of_rotated_rectangle(angle_deg: float) -> None:
    K = intrinsics(640, 480, 50.0)
    cam = CameraModel(K, np.zeros(5), look_at([0.0, 0.0, 0.40], [0.0, 0.0, 0.0]))
    spec = PelletSpec(0.020, 0.040)
    f_px = cam.focal() / (0.40 - spec.diameter / 2)
    centre = (301.3, 262.7)
    rgb = _rectangle_image(centre, (spec.length * f_px, spec.diameter * f_px), angle_deg,
                           int(angle_deg * 10))
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    mask, regions = segment(rgb, "nayar", single_area_px(cam, spec))
    assert len(regions) == 1 and not regions[0].cluster
    det = isolated_pose(gray, mask, regions[0], cam, spec)
    assert det.state == "sleeping" and det.yaw is not None
    want = image_angle_to_yaw(cam, np.array(centre), math.radians(angle_deg), spec.diameter / 2)
    assert math.degrees(axis_error(det.yaw, want)) < 0.5
    # the centre lands near the rectangle's (a rectangle is not quite a cylinder's silhouette
    # seen off-axis, so the perspective refinement moves it a little), at the axis height
    ground = cam.pixel_to_plane(np.array([centre]), spec.diameter / 2)[0]
    assert np.hypot(*(np.asarray(det.position)[:2] - ground[:2])) < 0.001
    assert abs(det.position[2] - spec.diameter / 2) < 1e-6


# -- clusters: the longest-edge heuristic (Algorithm 2) and its helpers ---------------------
def _camera() -> CameraModel:
    """The capture-pose camera of the sim: 640×480, 50° vertical fov, 0.40 m above the table."""
    return CameraModel(intrinsics(640, 480, 50.0), np.zeros(5), look_at([0, 0, 0.40], [0, 0, 0]))


def _pellets_image(cam: CameraModel, spec: PelletSpec, pellets: list[tuple[np.ndarray, np.ndarray]],
                   seed: int = 0) -> np.ndarray:
    """Dark anti-aliased cylinder silhouettes (centre, axis) on a lit table, RGB8 with noise."""
    s = SUPERSAMPLE
    big = np.full((480 * s, 640 * s), 200, np.uint8)
    centers, axes = np.array([c for c, _ in pellets]), np.array([a for _, a in pellets])
    for poly in silhouettes(cam, centers, axes, spec.diameter, spec.length):
        cv2.fillPoly(big, [np.round((poly + 0.5) * s - 0.5).astype(np.int32)], 12)
    grey = cv2.resize(big, (640, 480), interpolation=cv2.INTER_AREA).astype(np.float32)
    grey += np.random.default_rng(seed).normal(0, 1.5, grey.shape)
    return np.dstack([np.clip(grey, 0, 255).astype(np.uint8)] * 3)


def _slant_on_base(spec: PelletSpec, base_xy: tuple[float, float], base_yaw: float,
                   incl: float, along: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A slant pellet crossing a sleeping base at right angles and resting on it.

    Its lower end is on the table; it touches the base where its axis passes one diameter
    from the base's axis (`along` shifts the crossing along the base).
    """
    r, L = spec.diameter / 2, spec.length
    # horizontal distance from the lower end's centre to the base axis, for contact
    reach = (2 * r + r * (1 - math.cos(incl)) * math.cos(incl)) / math.sin(incl)
    u = np.array([math.cos(base_yaw), math.sin(base_yaw)])  # along the base
    w = np.array([-u[1], u[0]])  # the slant's horizontal direction, rising towards the base
    low = np.asarray(base_xy) + u * along - w * reach
    axis = np.array([w[0] * math.cos(incl), w[1] * math.cos(incl), math.sin(incl)])
    center = np.array([low[0], low[1], r * math.cos(incl)]) + axis * L / 2
    return center, axis


def _cluster(rgb: np.ndarray, cam: CameraModel, spec: PelletSpec) -> list[Detection]:
    mask, regions = segment(rgb, "nayar", single_area_px(cam, spec))
    assert len(regions) == 1  # one blob (flagged a cluster or not: its pose is asked for here)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    return cluster_poses(gray, regions[0], cam, spec)


def _nearest(dets: list[Detection], center: np.ndarray) -> tuple[Detection, float]:
    det = min(dets, key=lambda d: float(np.linalg.norm(np.subtract(d.position, center))))
    return det, 1000 * float(np.linalg.norm(np.subtract(det.position, center)))


def test_strip_extreme_and_densify() -> None:
    square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    pts = densify(square, 0.5)
    gaps = np.hypot(*np.diff(np.vstack([pts, pts[:1]]), axis=0).T)
    assert gaps.max() <= 0.5 + 1e-9 and len(pts) == 80
    d, n = np.array([-1.0, 0.0]), np.array([0.0, 1.0])  # along −x, across +y
    # the smallest coordinate along −x is at x = 10 (t = −10) within 2 ≤ y ≤ 8
    assert strip_extreme(pts, np.zeros(2), d, n, (2.0, 8.0)) == pytest.approx(-10.0)
    assert strip_extreme(pts, np.zeros(2), d, n, (2.0, 8.0), (-5.0, 1.0)) == pytest.approx(0.0)
    assert strip_extreme(pts, np.zeros(2), d, n, (20.0, 30.0)) is None


def test_strip_extremes_equal_one_strip_at_a_time() -> None:
    """The batched strips give exactly `strip_extreme`'s figures, NaN for an empty strip."""
    rng = np.random.default_rng(3)
    pts = rng.integers(0, 120, (400, 2)).astype(np.float64)
    origins = rng.uniform(20, 100, (9, 2))
    ang = rng.uniform(0, 2 * math.pi, 9)
    d = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    n = np.stack([-d[:, 1], d[:, 0]], axis=1)
    windows = np.stack([rng.uniform(-40, 0, 9), rng.uniform(0, 40, 9)], axis=1)
    windows[4] = (500.0, 600.0)  # no point this far along: an empty strip
    got = strip_extremes(pts, origins, d, n, (2.0, 9.0), windows)
    for k in range(9):
        one = strip_extreme(pts, origins[k], d[k], n[k], (2.0, 9.0), tuple(windows[k]))
        assert (np.isnan(got[k]) if one is None else got[k] == one)
    assert np.isnan(got[4])


def test_align_to_outline_recovers_a_shift_from_the_free_part() -> None:
    """A standing pellet's outline, a neighbour hiding a quarter of it, shifted sub-pixel."""
    cam = _camera()
    poly = silhouette(cam, np.array([0.06, 0.03, 0.02]), np.array([0, 0, 1.0]), 0.020, 0.040)
    centre = poly.mean(axis=0)
    seen = densify(poly, 1.0) + [0.8, -0.5]
    ang = np.arctan2(*(seen - centre).T[::-1])
    seen = seen[(ang < 0.3) | (ang > 0.3 + math.pi / 2)]  # a neighbour hides a quarter
    shift = align_to_outline(poly, np.round(seen * 4) / 4, 2.5)
    assert shift is not None and np.hypot(*(shift - [0.8, -0.5])) < 0.1
    # points all along one straight line fix only one direction
    line = np.c_[np.linspace(5, 25, 40), np.full(40, 5.0)]
    box = np.array([[0.0, 4.0], [30.0, 4.0], [30.0, 20.0], [0.0, 20.0]])
    assert align_to_outline(box, line, 2.5) is None


def test_segment_distance() -> None:
    p0, p1 = np.array([[0.0, 0, 0], [0, 0, 0]]), np.array([[1.0, 0, 0], [1, 0, 0]])
    # a crossing above the middle, and a segment beyond the first one's end
    dist, s, t = segment_distance(p0, p1, np.array([0.5, -1, 2.0]), np.array([0.5, 1, 2.0]))
    assert (dist[0], s[0], t[0]) == pytest.approx((2.0, 0.5, 0.5))
    dist, s, t = segment_distance(p0, p1, np.array([3.0, 0, 0]), np.array([4.0, 0, 1]))
    assert (dist[0], s[0], t[0]) == pytest.approx((2.0, 1.0, 0.0))
    # parallel segments side by side
    dist, _, _ = segment_distance(p0, p1, np.array([0.2, 0.3, 0]), np.array([0.8, 0.3, 0]))
    assert dist[0] == pytest.approx(0.3)


@pytest.mark.parametrize("incl_deg, yaw_deg, away", [(0.0, 20.0, True), (0.0, 107.0, True),
                                                     (40.0, 63.0, True), (40.0, 150.0, False)])
def test_register_to_edge_recovers_the_pellet(incl_deg: float, yaw_deg: float, away: bool) -> None:
    """The side and end of a pellet's own silhouette give back its pose, perspective and all."""
    cam, spec = _camera(), PelletSpec(0.020, 0.040)
    incl, yaw = math.radians(incl_deg), math.radians(yaw_deg)
    r, L = spec.diameter / 2, spec.length
    w = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    axis = np.array([w[0] * math.cos(incl), w[1] * math.cos(incl), math.sin(incl)])
    anchor = np.array([0.045, -0.03, 0.0])  # the end the edge is registered at, off-centre
    z_anchor = r * math.cos(incl) + (0.0 if away else L * math.sin(incl))
    start = anchor + np.array([0, 0, z_anchor])
    center = start + (axis if away else -axis) * L / 2
    if not away:
        axis = -axis
    poly = silhouette(cam, center, axis, spec.diameter, L)
    # the observed side: the generator on one side, seen as the silhouette's long edge
    side = np.array([-w[1], w[0], 0.0]) * r
    g = cam.project(np.vstack([center - axis * L / 2 + side, center + axis * L / 2 + side]))
    d = (g[1] - g[0]) / np.linalg.norm(g[1] - g[0])
    n = np.array([-d[1], d[0]])
    if (cam.project(center[None])[0] - g[0]) @ n < 0:
        n = -n
    r_px = r * cam.focal() / (0.40 - z_anchor)
    t = strip_extreme(densify(poly, 0.25), g[0], d, n, (0.3 * r_px, 1.7 * r_px))
    assert t is not None
    c, a = register_to_edge(cam, spec, (g[0] + d * t)[None], d[None], n[None],
                            np.array([incl]), np.array([away]))
    assert 1000 * np.linalg.norm(c[0] - center) < 0.15
    assert math.degrees(math.acos(min(abs(float(a[0] @ axis)), 1.0))) < 0.2


def test_cluster_sleeping_pellet_touching_two_others() -> None:
    """A sleeping pellet touched at its end and on its side: all three found, to the degree."""
    cam, spec = _camera(), PelletSpec(0.020, 0.040)
    r, L = spec.diameter / 2, spec.length
    yaw = math.radians(12)
    u = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    n = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    a_c = np.array([0.010, 0.004, r])
    # B lies across A's end, its side against A's end face; C's end butts A's side
    b_c = a_c + u * (L / 2 + r - 0.0002) + n * 0.007
    c_c = a_c - u * 0.006 - n * (r + L / 2 - 0.0002)
    truth = [(a_c, u), (b_c, n), (c_c, n)]
    dets = _cluster(_pellets_image(cam, spec, truth, 1), cam, spec)
    assert len(dets) == 3
    for c, a in truth:
        det, err_mm = _nearest(dets, c)
        assert det.state == "sleeping" and det.yaw is not None
        assert err_mm < 1.0
        assert math.degrees(axis_error(det.yaw, math.atan2(a[1], a[0]))) < 1.0


@pytest.mark.parametrize("incl_deg", [35.0, 48.0])
def test_cluster_slant_on_its_base(incl_deg: float) -> None:
    """A slant resting across a sleeping base: its raised end is no standing pellet, and
    resting on the base fixes its inclination."""
    cam, spec = _camera(), PelletSpec(0.020, 0.040)
    base = (np.array([0.02, 0.01, spec.diameter / 2]), axis_vector(math.radians(25), 0.0))
    slant = _slant_on_base(spec, (0.02, 0.01), math.radians(25), math.radians(incl_deg), 0.004)
    dets = _cluster(_pellets_image(cam, spec, [base, slant], 2), cam, spec)
    assert sorted(d.state for d in dets) == ["slant", "sleeping"]
    det, err_mm = _nearest(dets, slant[0])
    assert det.state == "slant" and det.yaw is not None and det.rise_yaw is not None
    assert err_mm < 1.5
    assert abs(math.degrees(det.inclination) - incl_deg) < 3.0
    assert math.degrees(axis_error(det.yaw, math.atan2(slant[1][1], slant[1][0]))) < 1.5
    # it rises towards the base
    assert math.cos(det.rise_yaw - math.atan2(slant[1][1], slant[1][0])) > 0.99
    det, err_mm = _nearest(dets, base[0])
    assert det.state == "sleeping" and err_mm < 1.0


def test_cluster_standing_pellet_beside_a_sleeping_one() -> None:
    """Hough's circle is taken for a standing pellet when its silhouette fits the blob."""
    cam, spec = _camera(), PelletSpec(0.020, 0.040)
    r = spec.diameter / 2
    sleeping = (np.array([-0.03, 0.02, r]), axis_vector(math.radians(70), 0.0))
    standing = (np.array([-0.03 + 0.0201, 0.02 - 0.0055, spec.length / 2]), np.array([0, 0, 1.0]))
    dets = _cluster(_pellets_image(cam, spec, [sleeping, standing], 3), cam, spec)
    assert sorted(d.state for d in dets) == ["sleeping", "standing"]
    det, err_mm = _nearest(dets, standing[0])
    assert det.state == "standing" and err_mm < 1.0
    det, err_mm = _nearest(dets, sleeping[0])
    assert det.state == "sleeping" and err_mm < 1.0


def test_pipeline_sends_a_blob_one_pellet_does_not_explain_to_the_heuristic() -> None:
    """Two touching standing pellets make one blob too small to be flagged a cluster."""
    cam, spec = _camera(), PelletSpec(0.020, 0.040)
    up = np.array([0.0, 0.0, 1.0])
    truth = [(np.array([0.03, -0.02, spec.length / 2]), up),
             (np.array([0.03 + 0.0199, -0.0135, spec.length / 2]), up)]
    rgb = _pellets_image(cam, spec, truth, 4)
    seg = segment_frame(rgb, cam, spec)
    assert len(seg.regions) == 1 and not seg.regions[0].cluster
    dets = pose_regions(rgb, seg, cam, spec, "svd", None, "heuristic")
    assert [d.state for d in dets] == ["standing", "standing"]
    for c, _ in truth:
        assert _nearest(dets, c)[1] < 1.0


def test_blob_axis_is_the_svd_of_the_pixels() -> None:
    from cell.vision.pose import blob_axis

    mask = np.zeros((80, 90), np.uint8)
    cv2.ellipse(mask, (41, 37), (30, 9), 28.0, 0, 360, 255, -1)
    ys, xs = np.nonzero(mask)
    pts = np.c_[xs, ys].astype(np.float64)
    mean = pts.mean(axis=0)
    _, s, vt = np.linalg.svd((pts - mean) / math.sqrt(len(pts)), full_matrices=False)
    centroid, angle, major, minor = blob_axis(mask)
    assert np.allclose(centroid, mean, atol=1e-9)
    assert axis_error(angle, math.atan2(vt[0, 1], vt[0, 0])) < 1e-9
    assert major == pytest.approx(s[0], rel=1e-9) and minor == pytest.approx(s[1], rel=1e-9)


def test_silhouette_iou_on_a_crop_is_the_frames() -> None:
    from cell.vision.pose import silhouette_iou

    frame = np.zeros((60, 80), np.uint8)
    frame[20:40, 5:30] = 255
    poly = np.array([[-6.0, 18.0], [33.4, 21.0], [31.0, 44.6], [-3.0, 41.0]])  # off the frame
    crop = frame[20:40, 5:30]
    whole = silhouette_iou(frame, poly)
    assert 0.5 < whole < 1.0
    assert silhouette_iou(crop, poly, (5, 20), frame.shape[:2]) == pytest.approx(whole, abs=1e-12)


def test_a_dense_blob_tries_more_edges_than_a_small_one() -> None:
    from cell.vision.cluster_propose import (
        EDGES_PER_PELLET,
        EDGES_TRIED,
        SMALL_BLOB,
        ClusterView,
    )
    from cell.vision.segmentation import Region

    K = intrinsics(640, 480, 50.0)
    cam = CameraModel(K, np.zeros(5), look_at([0.0, 0.0, 0.40], [0.0, 0.0, 0.0]))
    spec = PelletSpec(0.020, 0.040)
    single = single_area_px(cam, spec)
    gray = np.full((480, 640), 200.0, np.float32)
    for pellets in (1.5, SMALL_BLOB, 8.0):
        side = int(math.sqrt(pellets * single))
        mask = np.full((side, side), 255, np.uint8)
        contour = np.array([[100, 100], [100 + side - 1, 100], [100 + side - 1, 100 + side - 1],
                            [100, 100 + side - 1]], np.int32)
        region = Region(contour, float(side * side), True, 0.0, (100, 100, side, side), mask)
        view = ClusterView(gray, region, cam, spec)
        got = view.tried(EDGES_TRIED, EDGES_PER_PELLET)
        area = np.count_nonzero(view.remaining) / single
        if area <= SMALL_BLOB:
            assert got == EDGES_TRIED
        else:
            assert got == EDGES_TRIED + math.ceil(EDGES_PER_PELLET * (area - SMALL_BLOB))
            assert got > EDGES_TRIED


def test_occlusion_edges_show_the_step_inside_a_blob_only() -> None:
    from cell.vision.cluster import edge_support, occlusion_edges

    gray = np.full((60, 80), 200.0, np.float32)
    gray[10:50, 10:70] = 12.0  # one blob of two pellets: a darker one ...
    gray[10:50, 40:70] = 30.0  # ... and a lighter one beside it, the step at x = 40
    mask = (gray < 100).astype(np.uint8)
    edges = occlusion_edges(gray, mask)
    assert edges[30, 39:41].max() > 5 * edges[30, 20]  # the internal step
    assert edges[5, 5] == 0.0 and edges[10, 30] == 0.0  # outside, and on the blob's outline
    under = np.zeros(mask.shape, bool)
    under[10:50, 10:70] = True
    on_step = np.array([[40.0, 12.0], [40.0, 48.0], [41.0, 48.0], [41.0, 12.0]])
    off_step = on_step - [15.0, 0.0]
    strong, n = edge_support(edges, on_step, under)
    weak, _ = edge_support(edges, off_step, under)
    assert n > 20 and strong > 3 * weak
    assert edge_support(edges, on_step + [100.0, 0.0], under) == (0.0, 0)
