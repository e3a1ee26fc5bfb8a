"""Segmentation on real rendered frames: Nayar reflectance ratios against Otsu."""

from __future__ import annotations

import numpy as np
import pytest

from cell.vision.pipeline import single_area_px
from cell.vision.pose import PelletSpec
from cell.vision.segmentation import iou, quantile, segment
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
