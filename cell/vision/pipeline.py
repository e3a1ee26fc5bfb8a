"""The perception pipeline of one frame: segment, then pose every region (pure function)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cell.vision.camera import CameraModel
from cell.vision.cluster_search import cluster_poses
from cell.vision.fit import fit_cluster
from cell.vision.geometry import image_angle_to_yaw
from cell.vision.learned import OrientationModel, crop_features
from cell.vision.pose import Detection, PelletSpec, blob_axis, isolated_pose, single_area_px
from cell.vision.segmentation import RatioParams, Region, segment, to_gray

ISOLATED_MIN_IOU = 0.85


@dataclass
class FrameResult:
    """What one frame gave: the mask, regions and pellets."""

    mask: np.ndarray
    regions: list[Region]
    pellets: list[Detection] = field(default_factory=list)


def segment_frame(
    rgb: np.ndarray,
    cam: CameraModel,
    spec: PelletSpec,
    method: str = "nayar",
    params: RatioParams = RatioParams(),
) -> FrameResult:
    """Segment a frame into pellet regions (clusters flagged)."""
    mask, regions = segment(rgb, method, single_area_px(cam, spec), params)
    return FrameResult(mask, regions)


def pose_regions(
    rgb: np.ndarray,
    result: FrameResult,
    cam: CameraModel,
    spec: PelletSpec,
    isolated: str = "svd",
    model: OrientationModel | None = None,
    cluster: str = "fit",
) -> list[Detection]:
    """Pose of every region: isolated ones by Hough/SVD or PCA+SVR, clusters by Algorithm 2."""
    gray = to_gray(rgb)
    out: list[Detection] = []
    f_px = cam.focal() / max(cam.center[2] - spec.diameter / 2, 1e-6)
    for region in result.regions:
        if region.cluster:
            if cluster == "fit":
                out.extend(fit_cluster(gray, region.mask, region.bbox, cam, spec))
            else:
                out.extend(cluster_poses(gray, region, cam, spec))
            continue
        yaw = None
        method = "svd"
        if isolated == "pca_svr" and model is not None:
            centroid, _, _, _ = blob_axis(region.mask)
            feats = crop_features(region.mask, centroid, spec.length * f_px)
            angle = float(model.predict(feats)[0])
            x, y = region.bbox[:2]
            yaw = image_angle_to_yaw(cam, centroid + [x, y], angle, spec.diameter / 2)
            method = "pca_svr"
        det = isolated_pose(gray, result.mask, region, cam, spec, yaw, method)
        if det.score < ISOLATED_MIN_IOU:
            # one pellet does not explain this blob: touching pellets, treat it as a cluster
            region.cluster = True
            if cluster == "fit":
                out.extend(fit_cluster(gray, region.mask, region.bbox, cam, spec))
            else:
                out.extend(cluster_poses(gray, region, cam, spec) or [det])
            continue
        out.append(det)
    return out


def detect_frame(
    rgb: np.ndarray,
    cam: CameraModel,
    spec: PelletSpec,
    segmentation: str = "nayar",
    isolated: str = "svd",
    model: OrientationModel | None = None,
    cluster: str = "fit",
) -> FrameResult:
    """Segment and pose one frame."""
    result = segment_frame(rgb, cam, spec, segmentation)
    result.pellets = pose_regions(rgb, result, cam, spec, isolated, model, cluster)
    return result
