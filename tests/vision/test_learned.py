"""PCA+SVR orientation model: plain-array persistence and the packaged model on sim frames."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cell.config import CellConfig
from cell.vision.evaluate import true_yaw
from cell.vision.geometry import axis_error, yaw_to_image_angle
from cell.vision.learned import CROP, ModelError, OrientationModel, crop_features
from cell.vision.pipeline import segment_frame
from cell.vision.pose import PelletSpec
from cell.workers.perception import PACKAGED_MODEL, load_model
from tests.vision.conftest import Scene


@pytest.fixture(scope="module")
def model() -> OrientationModel:
    """The packaged model."""
    return OrientationModel.load(PACKAGED_MODEL)


def _features(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(0, 1, size=(n, CROP * CROP)).astype(np.float32)


def _rewrite(src: Path, dst: Path, **changes: object) -> None:
    """Copy an .npz with some fields replaced."""
    with np.load(src, allow_pickle=False) as f:
        fields = {k: f[k] for k in f.files}
    fields.update(changes)
    np.savez(dst, **fields)


def test_save_load_round_trip(model: OrientationModel, tmp_path: Path) -> None:
    path = tmp_path / "m.npz"
    model.save(path)
    again = OrientationModel.load(path)
    feats = _features(16, 0)
    assert np.array_equal(model.predict(feats), again.predict(feats))
    assert np.all((again.predict(feats) >= 0) & (again.predict(feats) < math.pi))


def test_load_refuses_pickled_arrays(model: OrientationModel, tmp_path: Path) -> None:
    good, bad = tmp_path / "good.npz", tmp_path / "bad.npz"
    model.save(good)
    _rewrite(good, bad, mean=np.array([{"payload": 1}], dtype=object))
    with pytest.raises(ValueError):
        OrientationModel.load(bad)


def test_load_refuses_other_versions(model: OrientationModel, tmp_path: Path) -> None:
    good, bad = tmp_path / "good.npz", tmp_path / "v2.npz"
    model.save(good)
    _rewrite(good, bad, version=np.array(2))
    with pytest.raises(ValueError, match="version"):
        OrientationModel.load(bad)


@pytest.mark.parametrize("damage", ["truncated", "nan weights", "a short mean", "not a zip"])
def test_a_damaged_model_file_is_refused_and_perception_falls_back(
    model: OrientationModel, tmp_path: Path, damage: str, caplog: pytest.LogCaptureFixture
) -> None:
    good, bad = tmp_path / "good.npz", tmp_path / "bad.npz"
    model.save(good)
    if damage == "truncated":
        bad.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    elif damage == "nan weights":
        _rewrite(good, bad, dual0=np.full(model.dual[0].shape, np.nan))
    elif damage == "a short mean":
        _rewrite(good, bad, mean=model.mean[:10])
    else:
        bad.write_text("orientation model, honest")
    with pytest.raises(ModelError, match=str(bad)):
        OrientationModel.load(bad)
    cfg = CellConfig.model_validate({"perception": {"model_path": str(bad)}})
    assert load_model(cfg) is None  # the worker uses SVD for isolated pellets instead
    assert str(bad) in caplog.text


def test_packaged_model_on_isolated_sleeping_pellets(
    model: OrientationModel, scenes: list[Scene], spec: PelletSpec
) -> None:
    errors = []
    for scene in scenes:
        cam = scene.cam
        result = segment_frame(scene.frame.rgb, cam, spec)
        f_px = cam.focal() / (cam.center[2] - spec.diameter / 2)
        for t in scene.truth:
            if t["state"] != "sleeping" or t["touching"] or t["location"] != "pick_area":
                continue
            u, v = cam.project(np.asarray(t["position"])[None])[0]
            region = next(r for r in result.regions
                          if r.bbox[0] <= u < r.bbox[0] + r.bbox[2]
                          and r.bbox[1] <= v < r.bbox[1] + r.bbox[3]
                          and r.mask[int(v) - r.bbox[1], int(u) - r.bbox[0]])
            ys, xs = np.nonzero(region.mask)
            centroid = np.array([xs.mean(), ys.mean()])
            angle = float(model.predict(crop_features(region.mask, centroid,
                                                      spec.length * f_px))[0])
            want = yaw_to_image_angle(cam, np.asarray(t["position"]), true_yaw(t["quat"]))
            errors.append(math.degrees(axis_error(angle, want)))
    assert len(errors) >= 5
    assert max(errors) < 3.0, errors
    assert float(np.mean(errors)) < 1.5, errors
