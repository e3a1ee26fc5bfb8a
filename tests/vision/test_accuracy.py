"""CI-sized perception accuracy: the benchmark core on a few scenes, against the issue-3 gates.

Asserted: segmentation IoU, isolated pellets, and the clustered pellets' sleeping-axis and
position gates for every configuration (the silhouette fit and the longest-edge heuristic
alike). The full figures are measured by `cell bench perception` (BENCHMARKS.md).
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import pytest

from cell.bench.perception import GATES, format_report, run_perception_bench
from cell.config import CellConfig
from cell.vision.pipeline import FrameResult, detect_frame, pose_regions, segment_frame
from cell.vision.pose import PelletSpec
from tests.vision.conftest import Scene

logger = logging.getLogger(__name__)

SCENES = 6


@pytest.fixture(scope="module")
def bench(cfg: CellConfig) -> dict[str, Any]:
    """The benchmark on a small subset: 6 ten-pellet scenes, no dense run, no holes."""
    result = run_perception_bench(cfg, scenes=SCENES, seed=0, dense_scenes=0, holes=False)
    logger.info("\n%s", format_report(result))
    return result


def test_segmentation_iou_gate(bench: dict[str, Any]) -> None:
    seg = bench["main"]["segmentation"]
    assert seg["nayar"]["iou"]["mean"] >= GATES["iou"]
    assert seg["nayar"]["iou"]["min"] >= GATES["iou"]
    assert seg["nayar"]["iou"]["mean"] > seg["otsu"]["iou"]["mean"] + 0.2


@pytest.mark.parametrize("config", ["svd+fit", "pca_svr+fit"])
def test_isolated_sleeping_orientation_gate(bench: dict[str, Any], config: str) -> None:
    iso = bench["main"]["pose"][config]["isolated"]
    axis = iso["axis_deg"]["sleeping"]
    assert axis["n"] >= 6
    assert axis["mean"] <= GATES["axis_deg"]
    # the isolated sleeping pellets are posed by the isolated method named in the config
    method = config.split("+")[0]
    assert bench["main"]["pose"][config]["by_method"][method]["matched"] >= axis["n"] // 2


@pytest.mark.parametrize("config", ["svd+fit", "pca_svr+fit", "svd+heuristic"])
def test_isolated_position_gate(bench: dict[str, Any], config: str) -> None:
    iso = bench["main"]["pose"][config]["isolated"]
    assert iso["recall"] >= 0.95
    assert iso["position_mm"]["all"]["mean"] <= GATES["position_mm"]


@pytest.mark.parametrize("config", ["svd+fit", "pca_svr+fit", "svd+heuristic"])
def test_clustered_gates(bench: dict[str, Any], config: str) -> None:
    """Pellets touching others: sleeping axis and position within the gates, none lost."""
    clustered = bench["main"]["pose"][config]["clustered"]
    axis = clustered["axis_deg"]["sleeping"]
    assert clustered["recall"] >= 0.9
    assert axis["n"] >= 8
    assert axis["mean"] <= GATES["axis_deg"]
    assert clustered["position_mm"]["all"]["mean"] <= GATES["position_mm"]
    # clustered regions are posed by the config's cluster method
    method = config.split("+")[1]
    assert bench["main"]["pose"][config]["by_method"][method]["clustered"] >= axis["n"]


def test_report_and_result_are_plain_data(bench: dict[str, Any]) -> None:
    import json

    text = format_report(bench)
    assert "| nayar |" in text and "PASS" in text
    assert json.loads(json.dumps(bench))["setup"]["scenes"] == SCENES


def test_bench_pose_equals_detect_frame(scenes: list[Scene], spec: PelletSpec) -> None:
    """The bench times segment_frame and pose_regions apart: together they are detect_frame."""
    scene = scenes[1]
    for isolated, cluster in (("svd", "fit"), ("svd", "heuristic")):
        whole = detect_frame(scene.frame.rgb, scene.cam, spec, isolated=isolated, cluster=cluster)
        seg = segment_frame(scene.frame.rgb, scene.cam, spec)
        parts = pose_regions(scene.frame.rgb, FrameResult(seg.mask, seg.regions), scene.cam,
                             spec, isolated, None, cluster)
        assert np.array_equal(whole.mask, seg.mask)
        assert [d.to_json() for d in whole.pellets] == [d.to_json() for d in parts]
