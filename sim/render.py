"""Camera images of the cell: tiny-renderer pass, shadow-map cast shadows, uneven light, noise."""

from __future__ import annotations

import argparse
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache, partial
from pathlib import Path

import cv2
import numpy as np
import pybullet as p

from cell.config import CellConfig, Lighting

logger = logging.getLogger(__name__)

GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])
EXPOSURE = 1.12  # lit table at the bright side comes out light grey (~210)
LIGHT_DISTANCE = 10.0  # m: the shadow-map "sun" is far away (nearly parallel rays)
SHADOW_MAP_PIXELS = 100_000  # budget of the shadow-map pass
SHADOW_PIXEL = 0.0008  # m per shadow-map pixel wanted (finest)
VIGNETTE = 0.25  # share of the unevenness spent on the lens vignette


@dataclass(frozen=True)
class LightingParams:
    """The light of one scene, drawn from the seed within the configured ranges."""

    azimuth: float  # rad, about +z from +x, of the direction towards the light
    elevation: float  # rad above the table
    shadow_strength: float  # share of the light removed in a cast shadow
    ambient: float  # share of the light that is diffuse (reaches faces turned away)
    unevenness: float  # largest relative drop of the illumination across the view
    gradient_azimuth: float  # rad: the illumination falls off along this direction
    spot: tuple[float, float]  # (x, y) m: centre of the brightest spot on the table
    noise_std: float  # sensor noise, grey levels
    shadows: bool = True

    def direction(self) -> np.ndarray:
        """Unit vector from the scene towards the light."""
        ce = math.cos(self.elevation)
        return np.array([ce * math.cos(self.azimuth), ce * math.sin(self.azimuth),
                         math.sin(self.elevation)])


def _between(rng: np.random.Generator, bounds: Sequence[float]) -> float:
    """A uniform draw within [lo, hi] (in either order)."""
    return float(rng.uniform(min(bounds), max(bounds)))


def sample_lighting(light: Lighting, seed: int) -> LightingParams:
    """Draw the scene's light from its own seeded stream (independent of the pellets)."""
    rng = np.random.default_rng([seed, 0x11647])
    return LightingParams(
        azimuth=math.radians(_between(rng, light.light_azimuth_deg)),
        elevation=math.radians(_between(rng, light.light_elevation_deg)),
        shadow_strength=_between(rng, light.shadow_strength),
        ambient=_between(rng, light.ambient),
        unevenness=_between(rng, light.unevenness),
        gradient_azimuth=float(rng.uniform(-math.pi, math.pi)),
        spot=(float(rng.uniform(-0.1, 0.1)), float(rng.uniform(-0.1, 0.1))),
        noise_std=light.noise_std,
        shadows=light.shadows,
    )


@dataclass
class Frame:
    """One rendered image with what the sim knows about each pixel."""

    rgb: np.ndarray  # HxWx3 uint8
    seg: np.ndarray  # HxW int32 body ids, -1 where nothing
    depth: np.ndarray  # HxW float32 m along the optical axis (far where nothing)
    shadow: np.ndarray  # HxW bool: the pixel's surface is in a cast shadow
    K: np.ndarray  # 3x3 intrinsics
    T_world_camera: np.ndarray  # 4x4 OpenCV camera pose


def intrinsics(width: int, height: int, fov_deg: float, supersample: int = 1) -> np.ndarray:
    """Pinhole K of a WxH frame rendered at `supersample` x the size and area-averaged down.

    The tiny renderer's own pass (vertical fov) has its principal point at (W/2, H/2 - 1) at
    every size. With pixel centres at integers, pixel u of the frame covers samples
    u_hi = s (u + 0.5) - 0.5 of the pass, so c = (c_hi + 0.5) / s - 0.5 and f = f_hi / s.
    """
    s = supersample
    f = height / 2 / math.tan(math.radians(fov_deg) / 2)
    cx = (s * width / 2 + 0.5) / s - 0.5
    cy = (s * height / 2 - 1.0 + 0.5) / s - 0.5
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def look_at(eye: Sequence[float], target: Sequence[float],
            down: Sequence[float] = (0.0, -1.0, 0.0)) -> np.ndarray:
    """OpenCV camera pose at eye looking at target, image 'down' as close to `down` as possible."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    y = np.asarray(down, float) - np.dot(down, z) * z
    if np.linalg.norm(y) < 1e-6:
        y = np.array([1.0, 0.0, 0.0]) - z[0] * z
    y /= np.linalg.norm(y)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = np.cross(y, z), y, z, eye
    return T


def capture_pose(cfg: CellConfig) -> np.ndarray:
    """Straight-down camera at the capture height over the pick area (image x = world +x)."""
    return look_at([0.0, 0.0, cfg.camera.capture_height], [0.0, 0.0, 0.0])


def view_matrix(T_world_camera: np.ndarray) -> list[float]:
    """PyBullet (OpenGL, column-major) view matrix of an OpenCV camera pose."""
    view = np.linalg.inv(np.asarray(T_world_camera, float) @ GL_FROM_CV)
    return [float(v) for v in view.T.flatten()]


def _depth_metres(buf: np.ndarray, near: float, far: float) -> np.ndarray:
    return (far * near / (far - (far - near) * buf)).astype(np.float32)


class _Unprojector:
    """World coordinates of every pixel along a direction, from the depth: (P - X) . e."""

    def __init__(self, T: np.ndarray, rays: np.ndarray, z: np.ndarray) -> None:
        self.centre = T[:3, 3]
        self.R = T[:3, :3]
        self.rays = rays
        self.z = z

    def along(self, e: np.ndarray, origin: np.ndarray | None = None) -> np.ndarray:
        """Coordinate of every pixel's world point along unit vector e, relative to origin."""
        off = float(np.dot(self.centre - (0.0 if origin is None else origin), e))
        return off + self.z * (self.rays @ (self.R.T @ e).astype(np.float32))

    def points(self, index: np.ndarray) -> np.ndarray:
        """World points (Kx3) of the pixels at flat indices `index`."""
        return (self.rays[index] * self.z[index, None]) @ self.R.T + self.centre


def _shadow_fraction(client: int, world: _Unprojector, valid: np.ndarray,
                     light: np.ndarray) -> np.ndarray:
    """How much of each pixel's world point the light cannot see (0..1), from a light depth map."""
    up = np.array([0.0, 0.0, 1.0]) if abs(light[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    back = light / np.linalg.norm(light)
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    upv = np.cross(back, right)
    # fit the light's view tightly around the seen points (a sparse sample is enough)
    sample = world.points(np.flatnonzero(valid)[::13])
    centre = sample.mean(axis=0)
    px, py = (sample - centre) @ right, (sample - centre) @ upv
    x0, x1, y0, y1 = float(px.min()), float(px.max()), float(py.min()), float(py.max())
    target = centre + right * (x0 + x1) / 2 + upv * (y0 + y1) / 2
    hw, hh = (x1 - x0) / 2 + 0.01, (y1 - y0) / 2 + 0.01
    pixel = max(SHADOW_PIXEL, math.sqrt(4 * hw * hh / SHADOW_MAP_PIXELS))
    nx, ny = max(16, math.ceil(2 * hw / pixel)), max(16, math.ceil(2 * hh / pixel))
    eye = target + back * LIGHT_DISTANCE
    vm = p.computeViewMatrix(eye.tolist(), target.tolist(), upv.tolist(), physicsClientId=client)
    near, far = LIGHT_DISTANCE - 2.0, LIGHT_DISTANCE + 1.0
    tan_y = ny * pixel / 2 / LIGHT_DISTANCE  # a far-away perspective camera: nearly parallel
    pm = p.computeProjectionMatrixFOV(math.degrees(2 * math.atan(tan_y)), nx / ny, near, far,
                                      physicsClientId=client)
    _, _, _, dbuf, _ = p.getCameraImage(
        nx, ny, vm, pm, renderer=p.ER_TINY_RENDERER, shadow=0,
        flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=client)
    zmap = _depth_metres(np.reshape(np.asarray(dbuf, np.float32), (ny, nx)), near, far)
    # farthest depth of each 3x3 neighbourhood: no acne on surfaces at grazing light
    zmax = cv2.dilate(zmap, np.ones((3, 3), np.uint8))
    zpt = world.along(-back, eye)  # depth along the light's view direction
    f = ny / 2 / tan_y
    col = world.along(right, eye) / zpt * f + nx / 2
    row = -world.along(upv, eye) / zpt * f + ny / 2 - 1
    bias = 0.001 + 0.5 * pixel / max(math.tan(math.asin(min(abs(light[2]), 0.999))), 0.05)
    # bilinear percentage-closer filtering: hard edges without the shadow map's stair steps;
    # a border of "far" around the map leaves points outside it lit
    zflat = np.pad(zmax, 1, constant_values=np.float32(np.inf)).reshape(-1)
    stride = nx + 2
    c0 = np.clip(np.floor(col), -1, nx)
    r0 = np.clip(np.floor(row), -1, ny)
    fc, fr = (col - c0).astype(np.float32), (row - r0).astype(np.float32)
    idx = (r0.astype(np.int32) + 1) * stride + (c0.astype(np.int32) + 1)
    np.clip(idx, 0, len(zflat) - stride - 2, out=idx)
    t = (zpt - bias).astype(np.float32)
    top = (1 - fc) * (zflat[idx] < t) + fc * (zflat[idx + 1] < t)
    bottom = (1 - fc) * (zflat[idx + stride] < t) + fc * (zflat[idx + stride + 1] < t)
    frac = np.where(valid, np.clip((1 - fr) * top + fr * bottom, 0, 1), np.float32(0.0))
    return frac


@lru_cache(maxsize=8)
def _rays(width: int, height: int, fov_deg: float, supersample: int = 1) -> np.ndarray:
    """Camera-frame ray per pixel (z = 1) of a frame, row-major, float32."""
    K = intrinsics(width, height, fov_deg, supersample)
    vv, uu = np.mgrid[0:height, 0:width].astype(np.float32)
    rays = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1],
                     np.ones_like(uu)], axis=-1).reshape(-1, 3)
    rays.flags.writeable = False
    return rays


NOISE_SHIFTS = 1 << 17


@lru_cache(maxsize=4)
def _noise_bank(seed: int, size: int) -> np.ndarray:
    """Unit Gaussian noise for one scene, a little longer than one frame."""
    bank = np.random.default_rng([seed, 0x5E45]).standard_normal(size + NOISE_SHIFTS,
                                                                   dtype=np.float32)
    bank.flags.writeable = False
    return bank


def _noise(seed: int, frame_index: int, size: int) -> np.ndarray:
    """Sensor noise of one frame: the scene's bank at a seeded shift (same seed+index, same)."""
    shift = int(np.random.default_rng([seed, frame_index, 0x5E46]).integers(NOISE_SHIFTS))
    return _noise_bank(seed, size)[shift:shift + size]


@lru_cache(maxsize=8)
def _radius2(width: int, height: int) -> np.ndarray:
    """Squared normalised distance of each pixel from the image centre."""
    vv, uu = np.mgrid[0:height, 0:width].astype(np.float32)
    r2 = ((uu - width / 2) ** 2 + (vv - height / 2) ** 2) / ((width / 2) ** 2 + (height / 2) ** 2)
    r2.flags.writeable = False
    return r2


def _illumination(world: _Unprojector, valid: np.ndarray, light: LightingParams,
                  shape: tuple[int, int]) -> np.ndarray:
    """Relative illumination (<= 1) per pixel: a gradient and a spot over the table, a vignette."""
    h, w = shape
    u = light.unevenness
    ga = light.gradient_azimuth
    x = world.along(np.array([1.0, 0.0, 0.0]))
    y = world.along(np.array([0.0, 1.0, 0.0]))
    t = np.clip((x * math.cos(ga) + y * math.sin(ga)) / 0.25, -1.0, 1.0)  # -1 bright, +1 dark
    r2 = np.clip(((x - light.spot[0]) ** 2 + (y - light.spot[1]) ** 2) / 0.3**2, 0.0, 1.0)
    fall = np.where(valid, 0.3 * (t + 1) + 0.4 * r2, 1.0)
    gain = 1.0 - (u * (1 - VIGNETTE)) * fall
    return gain.reshape(h, w) * (1.0 - u * VIGNETTE * _radius2(w, h))


MIXED_DEPTH = 0.002  # m: a pixel whose samples span more depth than this straddles an edge
TILE = 16  # frame pixels per side of the tiles drawn at the supersampled size
EDGE_LEVEL = 6  # grey-level step between neighbours that marks an edge to anti-alias
EDGE_DEPTH = 0.01  # relative depth step between neighbours that marks an edge


@dataclass
class _Pass:
    """Raw tiny-renderer output of one window of a pixel grid."""

    rgb: np.ndarray  # HxWx3 uint8
    depth: np.ndarray  # HxW float32 m
    seg: np.ndarray  # HxW int32
    valid: np.ndarray  # HxW bool: something was drawn


def _projection(K: np.ndarray, window: tuple[int, int, int, int], near: float,
                far: float) -> list[float]:
    """OpenGL projection (column-major) drawing window (c0, r0, w, h) of the pixel grid of K.

    The renderer puts its principal point at (w/2, h/2 - 1) of the image it draws; the
    off-axis terms move it to where K's grid has it, shifted by the window's origin.
    """
    c0, r0, w, h = window
    m = np.zeros((4, 4))
    m[0, 0], m[1, 1] = 2 * K[0, 0] / w, 2 * K[1, 1] / h
    m[0, 2] = (w + 2 * c0 - 2 * K[0, 2]) / w
    m[1, 2] = (2 * K[1, 2] - 2 * r0 - h + 2) / h
    m[2, 2], m[2, 3], m[3, 2] = (far + near) / (near - far), 2 * far * near / (near - far), -1.0
    return [float(v) for v in m.T.flatten()]


def _draw(client: int, view: list[float], near: float, far: float, light: np.ndarray,
          ambient: float, K: np.ndarray, window: tuple[int, int, int, int]) -> _Pass:
    """One tiny-renderer pass of a window of K's pixel grid, lit by the scene's sun."""
    w, h = window[2], window[3]
    _, _, rgba, dbuf, seg = p.getCameraImage(
        w, h, view, _projection(K, window, near, far), renderer=p.ER_TINY_RENDERER,
        shadow=0, lightDirection=light.tolist(), lightColor=[1, 1, 1],
        lightAmbientCoeff=ambient, lightDiffuseCoeff=1.0 - ambient, lightSpecularCoeff=0.0,
        physicsClientId=client)
    dbuf = np.reshape(np.asarray(dbuf, np.float32), (h, w))
    return _Pass(np.reshape(np.asarray(rgba, np.uint8), (h, w, 4))[..., :3],
                 _depth_metres(dbuf, near, far), np.reshape(np.asarray(seg, np.int32), (h, w)),
                 dbuf < 0.99999)


def _edges(lo: _Pass) -> np.ndarray:
    """Pixels whose footprint an edge crosses: a neighbour differs in body, colour or depth."""
    box = np.ones((3, 3), np.uint8)

    def spread(a: np.ndarray) -> np.ndarray:
        return cv2.dilate(a, box) - cv2.erode(a, box)

    colour = spread(lo.rgb).max(axis=2) > EDGE_LEVEL
    body = spread(lo.seg.astype(np.float32)) > 0
    depth = spread(lo.depth) > EDGE_DEPTH * lo.depth
    return colour | body | depth


def _windows(need: np.ndarray, tile: int) -> list[tuple[int, int, int, int]]:
    """Windows (c0, r0, w, h) covering `need`: runs of tiles along each row of tiles."""
    h, w = need.shape
    th, tw = -(-h // tile), -(-w // tile)
    padded = np.zeros((th * tile, tw * tile), bool)
    padded[:h, :w] = need
    tiles = np.asarray(padded.reshape(th, tile, tw, tile).any(axis=(1, 3)))
    out = []
    for i, row in enumerate(tiles):
        edges = np.flatnonzero(np.diff(np.r_[0, row.astype(np.int8), 0]))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            c0, r0 = int(a) * tile, i * tile
            out.append((c0, r0, min(int(b) * tile, w) - c0, min(tile, h - r0)))
    return out


def _majority(samples: np.ndarray, odd: np.ndarray) -> np.ndarray:
    """Index of the most frequent of each row's samples (N, n); ties alternate with `odd`."""
    n = samples.shape[1]
    counts = np.empty(samples.shape, np.int16)
    for k in range(n):
        counts[:, k] = (samples == samples[:, k:k + 1]).sum(axis=1)
    first = np.argmax(counts, axis=1)
    last = n - 1 - np.argmax(counts[:, ::-1], axis=1)
    return np.where(odd, last, first)


def render_frame(
    client: int, T_world_camera: np.ndarray, width: int, height: int, fov_deg: float,
    near: float, far: float, light: LightingParams, seed: int, frame_index: int = 0,
    shadows: bool | None = None, segmentation: bool = True, supersample: int = 1,
) -> Frame:
    """Render one camera frame with the scene's light; same seed and frame index, same image.

    Anti-aliasing: one sample per pixel at its centre, and `supersample`^2 samples (area
    average) at the pixels an edge crosses, drawn in windows at `supersample` x the size.
    The shadow test runs per sample where a pixel straddles a depth edge. The seg mask and
    depth of a pixel come from its majority sample; sensor noise is added last.
    """
    s = int(supersample)
    T = np.asarray(T_world_camera, float)
    K = intrinsics(width, height, fov_deg, s)
    L = light.direction()
    a = light.ambient
    draw = partial(_draw, client, view_matrix(T), near, far, L, a)
    lo = draw(K, (0, 0, width, height))
    n_lo, m = width * height, s * s
    need = _edges(lo) if s > 1 else np.zeros((height, width), bool)
    idx = np.flatnonzero(need)
    rows, cols = np.divmod(idx, width)
    di, dj = np.divmod(np.arange(m), s)
    hr, hc = rows[:, None] * s + di, cols[:, None] * s + dj  # (N, m) samples of those pixels
    hi = _Pass(np.empty((height * s, width * s, 3), np.uint8),
               np.empty((height * s, width * s), np.float32),
               np.empty((height * s, width * s), np.int32),
               np.empty((height * s, width * s), bool))
    if len(idx):
        K_hi = intrinsics(width * s, height * s, fov_deg)
        for c0, r0, w, h in _windows(need, TILE):
            win = draw(K_hi, (c0 * s, r0 * s, w * s, h * s))
            box = np.s_[r0 * s:(r0 + h) * s, c0 * s:(c0 + w) * s]
            hi.rgb[box], hi.depth[box], hi.seg[box], hi.valid[box] = (
                win.rgb, win.depth, win.seg, win.valid)
    rgb_s, depth_s, seg_s, valid_s = hi.rgb[hr, hc], hi.depth[hr, hc], hi.seg[hr, hc], \
        hi.valid[hr, hc]
    seg, depth, valid = lo.seg.reshape(-1), lo.depth.reshape(-1), lo.valid.reshape(-1)
    if len(idx):
        pick = _majority(seg_s, ((rows + cols) & 1).astype(bool))[:, None]
        seg[idx] = np.take_along_axis(seg_s, pick, axis=1)[:, 0]
        depth[idx] = np.take_along_axis(depth_s, pick, axis=1)[:, 0]
        valid[idx] = np.take_along_axis(valid_s, pick, axis=1)[:, 0]
    mixed_k = np.flatnonzero(np.ptp(depth_s, axis=1) > MIXED_DEPTH) if len(idx) else idx
    mixed = idx[mixed_k]
    rays_lo = _rays(width, height, fov_deg, s)
    world = _Unprojector(T, rays_lo, depth)
    use_shadows = light.shadows if shadows is None else shadows
    shade = np.zeros(n_lo, np.float32)
    shade_mixed = np.zeros((len(mixed), m), np.float32)
    if use_shadows and valid.any() and L[2] > 0:
        single = valid.copy()
        single[mixed] = False
        flat_hi = (hr[mixed_k] * (width * s) + hc[mixed_k]).reshape(-1)
        both = _Unprojector(T, np.concatenate([rays_lo, _rays(width * s, height * s,
                                                               fov_deg)[flat_hi]]),
                            np.concatenate([depth, depth_s[mixed_k].reshape(-1)]))
        frac = _shadow_fraction(client, both, np.concatenate(
            [single, valid_s[mixed_k].reshape(-1)]), L)
        shade, shade_mixed = frac[:n_lo].copy(), frac[n_lo:].reshape(-1, m)
    k = np.float32(light.shadow_strength)
    lit = lo.rgb.reshape(-1, 3) * (1.0 - k * shade)[:, None]
    if len(idx):
        g = np.repeat((1.0 - k * shade[idx])[:, None], m, axis=1)
        g[mixed_k] = 1.0 - k * shade_mixed
        lit[idx] = (rgb_s * g[..., None]).mean(axis=1)
        shade[mixed] = shade_mixed.mean(axis=1)
    flat = a + (1 - a) * max(L[2], 0.0)  # the renderer's brightness of a lit table
    gain = _illumination(world, valid, light, (height, width)) * (EXPOSURE / flat)
    out = lit.reshape(height, width, 3) * gain[..., None]
    if light.noise_std > 0:
        out += _noise(seed, frame_index, out.size).reshape(out.shape) * np.float32(light.noise_std)
    rgb = np.clip(out + 0.5, 0, 255).astype(np.uint8)
    segm = seg.reshape(height, width) if segmentation else np.where(
        valid.reshape(height, width), 0, -1).astype(np.int32)
    return Frame(rgb, segm, depth.reshape(height, width), shade.reshape(height, width) > 0.5,
                 K, T)


def save_capture(cfg: CellConfig, seed: int, out: Path, pellets: int | None = None) -> Path:
    """Reset a world from the seed and write its capture-pose frame as a PNG."""
    from sim.world import World

    world = World(cfg)
    try:
        world.reset(seed=seed, pellets=pellets)
        rgb = world.render(capture_pose(cfg))
    finally:
        world.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return out


def main(argv: list[str] | None = None) -> None:
    """Write a PNG of a seeded scene seen from the capture pose."""
    from cell.config import load_config

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--config", default=None, help="TOML file merged over the default")
    parser.add_argument("--set", action="append", default=[], help="key=value override")
    parser.add_argument("--seed", type=int, default=None, help="scene seed (default sim.seed)")
    parser.add_argument("--pellets", type=int, default=None, help="pellet count")
    parser.add_argument("--out", type=Path, default=Path("docs/img/capture.png"))
    args = parser.parse_args(argv)
    cfg = load_config(args.config, args.set)
    seed = cfg.sim.seed if args.seed is None else args.seed
    print(save_capture(cfg, seed, args.out, args.pellets))


if __name__ == "__main__":
    main()
