"""Machine-learning orientation of isolated sleeping pellets: PCA of crops + SVR (paper §3.1.2).

A crop is the blob's binary mask in a square window centred on its centroid, scaled so a
pellet is the same size in every crop, resized to `CROP`×`CROP`. PCA keeps the leading
components; two RBF support-vector regressors predict (cos 2θ, sin 2θ) of the image axis
angle θ, a representation without wrap-around (θ and θ + π are the same pellet), and
θ = atan2(sin, cos) / 2. The model is saved as plain arrays (`.npz`, loaded with
`allow_pickle=False`) and predicted with numpy alone, so no pickle is ever loaded.
"""

from __future__ import annotations

import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

CROP = 32
WINDOW_SCALE = 1.35  # crop side = WINDOW_SCALE × the pellet's length in pixels
MODEL_VERSION = 1


def crop_features(mask: np.ndarray, centroid: np.ndarray, length_px: float) -> np.ndarray:
    """A normalised CROP×CROP crop (flattened float32) of a blob mask around its centroid."""
    side = WINDOW_SCALE * length_px
    scale = CROP / side
    M = np.array(
        [[scale, 0, CROP / 2 - scale * centroid[0]], [0, scale, CROP / 2 - scale * centroid[1]]],
        np.float64,
    )
    crop = cv2.warpAffine(
        (mask > 0).astype(np.float32),
        M,
        (CROP, CROP),
        flags=cv2.INTER_AREA,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    return crop.reshape(-1)


def angle_targets(theta: np.ndarray) -> np.ndarray:
    """(cos 2θ, sin 2θ) of axis angles."""
    return np.c_[np.cos(2 * theta), np.sin(2 * theta)]


class ModelError(ValueError):
    """An orientation model file that cannot be used (the message names the file)."""


@dataclass
class OrientationModel:
    """PCA + two RBF SVRs as plain arrays."""

    mean: np.ndarray
    components: np.ndarray
    support: list[np.ndarray]
    dual: list[np.ndarray]
    intercept: np.ndarray
    gamma: np.ndarray

    def predict(self, features: np.ndarray) -> np.ndarray:
        """Image axis angles in [0, π) of crops (N, CROP²)."""
        z = (np.atleast_2d(features) - self.mean) @ self.components.T
        out = np.zeros((len(z), 2))
        for k in range(2):
            d2 = ((z[:, None, :] - self.support[k][None, :, :]) ** 2).sum(-1)
            out[:, k] = np.exp(-self.gamma[k] * d2) @ self.dual[k] + self.intercept[k]
        return np.mod(np.arctan2(out[:, 1], out[:, 0]) / 2, math.pi)

    def save(self, path: str | Path) -> None:
        """Write the model as an .npz of plain arrays."""
        np.savez_compressed(
            path,
            version=np.array(MODEL_VERSION),
            crop=np.array(CROP),
            window=np.array(WINDOW_SCALE),
            mean=self.mean,
            components=self.components,
            support0=self.support[0],
            support1=self.support[1],
            dual0=self.dual[0],
            dual1=self.dual[1],
            intercept=self.intercept,
            gamma=self.gamma,
        )

    @classmethod
    def load(cls, path: str | Path) -> OrientationModel:
        """Read a model written by `save` (plain arrays only; no pickle), checked array by
        array: a truncated, foreign or non-finite file is a ModelError naming the file."""
        try:
            with np.load(path, allow_pickle=False) as f:
                if int(f["version"]) != MODEL_VERSION or int(f["crop"]) != CROP:
                    raise ModelError(f"{path}: model version or crop size does not match")
                model = cls(
                    f["mean"].astype(float),
                    f["components"].astype(float),
                    [f["support0"].astype(float), f["support1"].astype(float)],
                    [f["dual0"].astype(float), f["dual1"].astype(float)],
                    f["intercept"].astype(float),
                    f["gamma"].astype(float),
                )
        except ModelError:
            raise
        except (OSError, EOFError, KeyError, ValueError, TypeError, zipfile.BadZipFile) as exc:
            raise ModelError(f"{path} is not a readable orientation model: {exc}") from exc
        model._check(path)
        return model

    def _check(self, path: str | Path) -> None:
        k = self.components.shape[0] if self.components.ndim == 2 else -1
        shapes_ok = (
            self.mean.shape == (CROP * CROP,)
            and self.components.shape == (k, CROP * CROP)
            and all(s.ndim == 2 and s.shape[1] == k for s in self.support)
            and all(d.shape == (s.shape[0],) for d, s in zip(self.dual, self.support, strict=True))
            and self.intercept.shape == (2,) and self.gamma.shape == (2,)
        )
        if not shapes_ok:
            raise ModelError(f"{path}: the model's arrays do not fit together")
        arrays = [self.mean, self.components, *self.support, *self.dual, self.intercept,
                  self.gamma]
        if not all(np.all(np.isfinite(a)) for a in arrays):
            raise ModelError(f"{path}: the model holds non-finite numbers")


def fit(
    features: np.ndarray,
    theta: np.ndarray,
    components: int = 24,
    C: float = 3.0,
    epsilon: float = 0.02,
    seed: int = 0,
) -> OrientationModel:
    """Fit PCA + SVR on crops and their image axis angles."""
    from sklearn.decomposition import PCA
    from sklearn.svm import SVR

    pca = PCA(n_components=components, random_state=seed).fit(features)
    z = pca.transform(features)
    gamma = 1.0 / (z.shape[1] * z.var())
    y = angle_targets(theta)
    support, dual, intercept = [], [], []
    for k in range(2):
        svr = SVR(kernel="rbf", C=C, epsilon=epsilon, gamma=gamma).fit(z, y[:, k])
        support.append(svr.support_vectors_.copy())
        dual.append(svr.dual_coef_.ravel().copy())
        intercept.append(float(svr.intercept_[0]))
    return OrientationModel(
        pca.mean_.copy(),
        pca.components_.copy(),
        support,
        dual,
        np.array(intercept),
        np.array([gamma, gamma]),
    )
