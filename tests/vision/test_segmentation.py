"""Segmentation on real rendered frames: Nayar reflectance ratios against Otsu."""

from __future__ import annotations

import numpy as np
import pytest

from cell.vision.pipeline import single_area_px
from cell.vision.pose import PelletSpec
from cell.vision.segmentation import (
    fill_small_holes,
    iou,
    quantile,
    ratio_image_mask,
    regions_from_mask,
    segment,
)
from tests.vision.conftest import Scene


def test_nayar_beats_otsu_on_shadowed_frames(scenes: list[Scene], spec: PelletSpec) -> None:
    for scene in scenes:
        truth = np.isin(scene.frame.seg, scene.bodies)
        single = single_area_px(scene.cam, spec)
        nayar, regions = segment(scene.frame.rgb, "nayar", single)
        otsu, _ = segment(scene.frame.rgb, "otsu", single)
        score, baseline = iou(nayar, truth), iou(otsu, truth)
        assert score >= 0.9, f"seed {scene.seed}: nayar IoU {score:.3f}"
        assert score >= baseline + 0.2, f"seed {scene.seed}: nayar {score:.3f}, otsu {baseline:.3f}"
        assert regions, "no regions"


def test_iou_of_masks() -> None:
    a = np.zeros((10, 10), np.uint8)
    b = np.zeros((10, 10), np.uint8)
    a[:, :5] = 255
    b[:, 5:] = 1
    assert iou(a, a) == 1.0
    assert iou(a, b) == 0.0
    b[:, 3:] = 1
    assert abs(iou(a, b) - 2 / 10) < 1e-12
    assert iou(np.zeros((3, 3)), np.zeros((3, 3))) == 1.0


@pytest.mark.parametrize("size", [1, 2, 3, 10, 601, 307_200])
def test_quantile_is_numpys_linear_quantile(size: int) -> None:
    rng = np.random.default_rng(size)
    values = (rng.random(size) * 255).astype(np.float32)
    for q in (0.0, 0.1, 0.5, 0.8, 0.9, 1.0):
        assert quantile(values, q) == pytest.approx(float(np.quantile(values, q)), rel=1e-6)
    assert quantile(values.reshape(-1, 1), 0.5) == pytest.approx(float(np.median(values)), rel=1e-6)


def test_ratio_edges_are_the_neighbour_ratio_test() -> None:
    from cell.vision.segmentation import RatioParams, _ratio_edges

    params = RatioParams()
    img = (np.random.default_rng(3).random((40, 50)) * 200 + 1).astype(np.float32)
    eps = 2.0 * params.noise_floor
    rx = np.abs(img[:, 1:] - img[:, :-1]) / (img[:, 1:] + img[:, :-1] + eps) >= params.connect
    ry = np.abs(img[1:, :] - img[:-1, :]) / (img[1:, :] + img[:-1, :] + eps) >= params.connect
    want = np.zeros(img.shape, bool)
    want[:, 1:] |= rx
    want[:, :-1] |= rx
    want[1:, :] |= ry
    want[:-1, :] |= ry
    assert np.array_equal(_ratio_edges(img, params) > 0, want)


def test_touching_groups_diagonal_regions_only() -> None:
    import cv2

    from cell.vision.segmentation import _touching

    img = np.zeros((12, 12), np.uint8)
    img[1:4, 1:4] = 1  # a
    img[4:6, 4:6] = 1  # b: touches a at a corner only (4-connected: apart)
    img[8:11, 8:11] = 1  # c: apart from both
    n, labels, stats, _ = cv2.connectedComponentsWithStats(img, connectivity=4)
    assert n == 4
    groups = sorted(sorted(g) for g in _touching(labels, stats, [1, 2, 3]))
    a, b, c = (int(labels[p]) for p in ((2, 2), (5, 5), (9, 9)))
    assert groups == sorted([sorted([a, b]), [c]])


def test_dark_windows_hold_every_dark_pixel_with_its_margin() -> None:
    from cell.vision.segmentation import dark_windows

    img = np.full((101, 143), 200.0, np.float32)
    img[10:20, 10:30] = 20.0
    img[70:90, 100:110] = 20.0
    img[95, 141] = 20.0  # a lone dark pixel in the last, partial block
    boxes = dark_windows(img, 100.0, 8)
    assert len(boxes) >= 1
    for a in boxes:  # disjoint
        for b in boxes:
            if a is not b:
                assert not (a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3])
    for y, x in zip(*np.nonzero(img < 100.0), strict=True):
        assert any(x0 <= x < x1 and y0 <= y < y1 and
                   (x - x0 >= 8 or x0 == 0) and (y - y0 >= 8 or y0 == 0) and
                   (x1 - x > 8 or x1 == 143) and (y1 - y > 8 or y1 == 101)
                   for x0, y0, x1, y1 in boxes)
    assert dark_windows(np.full((40, 40), 200.0, np.float32), 100.0, 8) == []


def test_dark_regions_are_every_region_darker_than_its_ring(scenes: list[Scene]) -> None:
    """The bright-median shortcut drops no pellet: the same regions as every ring's ratio."""
    import cv2

    from cell.vision.segmentation import (
        CANDIDATE_RATIO,
        RatioParams,
        _dark_regions,
        _pad,
        _ratio_edges,
        _ring,
        to_gray,
    )

    params = RatioParams()
    for scene in scenes:
        raw = np.maximum(to_gray(scene.frame.rgb) - params.black_level, 1.0)
        img = cv2.GaussianBlur(raw, (0, 0), params.blur_sigma)
        ref = quantile(img[::2, ::2], 0.9)
        edge = _ratio_edges(img, params)
        _, labels, stats, _ = cv2.connectedComponentsWithStats(
            cv2.bitwise_not(edge), connectivity=4, ltype=cv2.CV_32S)
        want = set()
        for lab in range(1, len(stats)):
            x, y, w, h = stats[lab, :4]
            values = img[y : y + h, x : x + w][labels[y : y + h, x : x + w] == lab]
            median = quantile(values, 0.5)
            if stats[lab, 4] < 4 or (median - ref) / (median + ref) >= CANDIDATE_RATIO:
                continue
            x0, y0, x1, y1 = _pad((x, y, x + w, y + h), img.shape, params)
            ring = _ring((labels[y0:y1, x0:x1] == lab).astype(np.uint8), params)
            if ring.any():
                surround = quantile(img[y0:y1, x0:x1][ring], params.surround_quantile)
                if (median - surround) / (median + surround) < params.pellet_ratio:
                    want.add(lab)
        got = _dark_regions(img, labels, stats, ref, params)
        assert want and set(got) == want, f"seed {scene.seed}"


def _ring_of_bars() -> np.ndarray:
    """A grey frame: four dark bars touching in a ring round a 30 px patch of table, a 2 px
    highlight on one bar, and a dark square alone inside the patch."""
    img = np.full((160, 160), 180, np.uint8)
    img[40:60, 40:120] = 20  # top bar
    img[100:120, 40:120] = 20  # bottom bar
    img[60:100, 40:60] = 20  # left
    img[60:100, 100:120] = 20  # right
    img[49:51, 80:82] = 120  # a highlight on the top bar
    img[74:86, 74:86] = 20  # alone in the patch (not touching the ring)
    return np.dstack([img] * 3)


def test_table_seen_between_touching_pellets_stays_a_hole_and_a_highlight_is_filled() -> None:
    mask = ratio_image_mask(_ring_of_bars()[..., 0].astype(np.float32))
    assert mask[50, 80] and mask[50, 81]  # the highlight: filled
    assert not mask[65:72, 65:95].any()  # the table between the bars: open
    assert mask[80, 80]  # the square inside it
    regions = regions_from_mask(mask, single_area_px=400.0)
    assert len(regions) == 2
    ring, alone = sorted(regions, key=lambda r: -r.area_px)
    x, y, w, h = ring.bbox
    full = np.zeros(mask.shape, bool)
    full[y:y + h, x:x + w] = ring.mask > 0
    assert not full[62:98, 62:98].any()  # neither the patch nor the square is the ring's
    assert full[45, 45] and full[110, 110]
    assert abs(ring.area_px - np.count_nonzero(full)) < 0.05 * ring.area_px
    assert 100 < alone.area_px < 160 and not alone.cluster


def test_fill_small_holes_fills_only_holes_up_to_its_size() -> None:
    mask = np.full((40, 40), 255, np.uint8)
    mask[5:8, 5:8] = 0  # 9 px
    mask[20:30, 20:30] = 0  # 100 px
    mask[0:3, 30:35] = 0  # open to the surround: no hole
    out = fill_small_holes(mask, 40)
    assert out[5:8, 5:8].all()
    assert not out[20:30, 20:30].any()
    assert not out[0:3, 30:35].any()
    assert fill_small_holes(mask, 150)[20:30, 20:30].all()
