"""Depth noise of a time-of-flight / structured-light camera (RealSense L515 / D400 class), for sim frames.

The model, applied to a clean metric depth image (0 = no return) in this order:

1. **Flying pixels** at depth edges: a pixel whose 3x3 neighbourhood spans more than ``edge_jump`` of depth
   is an edge pixel; with probability ``flying_prob`` it takes a depth mixed between the nearest and the
   farthest depth of its neighbourhood (uniform mix), as a ToF pixel that sees both surfaces does.
2. **Smooth distortion**: fractal gradient (Perlin) noise, ``perlin_octaves`` octaves from a lattice of
   ``perlin_cells`` cells across the image width, normalised to unit standard deviation over the image and
   scaled to ``perlin_std`` metres at 1 m, growing with depth squared (a calibration-type error).
3. **Per-pixel noise**: Gaussian, standard deviation ``pixel_std`` metres at 1 m, times depth squared.
4. **Missing pixels**: each valid pixel drops out (depth 0) with probability ``missing_fraction``.
5. **Quantisation** to ``depth_unit`` (the L515's 0.25 mm).

Every random draw comes from the ``numpy.random.Generator`` passed in; ``DepthNoise(enabled=False)`` (or
:meth:`DepthNoise.off`) returns the input unchanged. The gradient noise is our own vectorised numpy code
(no per-pixel Python loops): random unit gradients on the lattice corners, quintic fade, bilinear blend.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from cell.errors import ConfigError, InputError


#: Stand-in depth of invalid pixels in the min / max filters (m).
_FAR = 1.0e6


@dataclass(frozen=True)
class DepthNoise:
    """Parameters of the depth-noise model (see the module doc). Defaults: L515-like at about 1 m."""

    enabled: bool = True
    pixel_std: float = 0.001
    perlin_std: float = 0.001
    perlin_cells: float = 4.0
    perlin_octaves: int = 3
    perlin_persistence: float = 0.5
    missing_fraction: float = 0.003
    flying_prob: float = 0.3
    edge_jump: float = 0.01
    depth_unit: float = 0.00025

    def __post_init__(self) -> None:
        for name in ("pixel_std", "perlin_std", "missing_fraction", "flying_prob", "edge_jump", "depth_unit"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"depth noise {name} must be >= 0, got {getattr(self, name)}")
        if self.missing_fraction > 1 or self.flying_prob > 1:
            raise ConfigError("depth noise missing_fraction and flying_prob are probabilities in [0, 1]")
        if self.perlin_cells <= 0 or self.perlin_octaves < 1:
            raise ConfigError("depth noise perlin_cells must be > 0 and perlin_octaves >= 1")

    @staticmethod
    def off() -> "DepthNoise":
        return DepthNoise(enabled=False)

    def to_dict(self) -> dict:
        return asdict(self)

    def apply(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return apply_depth_noise(depth, self, rng)


def _fade(t: np.ndarray) -> np.ndarray:
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


def perlin(shape: tuple[int, int], cells: tuple[float, float], rng: np.random.Generator) -> np.ndarray:
    """One octave of 2-D gradient noise, float64 ``shape``, ``cells`` = (rows, cols) lattice cells across
    the image. Values lie in about [-0.7, 0.7], zero at lattice corners."""
    h, w = shape
    cy, cx = float(cells[0]), float(cells[1])
    gy_n, gx_n = int(np.ceil(cy)) + 1, int(np.ceil(cx)) + 1
    ang = rng.uniform(0.0, 2.0 * np.pi, (gy_n + 1, gx_n + 1))
    gxv, gyv = np.cos(ang), np.sin(ang)
    y = np.arange(h, dtype=np.float64) * (cy / h)
    x = np.arange(w, dtype=np.float64) * (cx / w)
    yi, xi = np.floor(y).astype(np.intp), np.floor(x).astype(np.intp)
    yf, xf = y - yi, x - xi
    Yi, Xi = yi[:, None], xi[None, :]
    Yf, Xf = yf[:, None], xf[None, :]

    def corner(dy: int, dx: int) -> np.ndarray:
        return gxv[Yi + dy, Xi + dx] * (Xf - dx) + gyv[Yi + dy, Xi + dx] * (Yf - dy)

    u, v = _fade(Xf), _fade(Yf)
    top = corner(0, 0) * (1 - u) + corner(0, 1) * u
    bottom = corner(1, 0) * (1 - u) + corner(1, 1) * u
    return top * (1 - v) + bottom * v


def fractal_noise(shape: tuple[int, int], cells: float, octaves: int, persistence: float,
                  rng: np.random.Generator, downsample: int = 4) -> np.ndarray:
    """Sum of ``octaves`` Perlin octaves (lattice doubling, amplitude times ``persistence``), normalised to
    zero mean and unit standard deviation. ``cells`` counts lattice cells across the image width. The sum is
    computed on a grid ``downsample`` times coarser and resized (bicubic): the noise is smooth at that scale
    (the finest octave keeps >= 8 coarse pixels per cell in the defaults), and it is ~15x faster."""
    h, w = shape
    f = max(1, int(downsample))
    while f > 1 and w / (f * cells * 2 ** (octaves - 1)) < 8:
        f //= 2
    hs, ws = max(2, -(-h // f)), max(2, -(-w // f))
    out = np.zeros((hs, ws), dtype=np.float64)
    amp = 1.0
    for k in range(octaves):
        c = cells * (2 ** k)
        out += amp * perlin((hs, ws), (c * h / w, c), rng)
        amp *= persistence
    if (hs, ws) != (h, w):
        out = cv2.resize(out.astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC).astype(np.float64)
    out -= out.mean()
    s = out.std()
    return out / s if s > 0 else out


def edge_mask(depth: np.ndarray, valid: np.ndarray, jump: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(edge, near, far): pixels whose valid 3x3 neighbourhood spans more than ``jump`` of depth, and that
    neighbourhood's nearest and farthest valid depth (3x3 min / max filters)."""
    kernel = np.ones((3, 3), np.uint8)
    big = np.where(valid, depth, _FAR).astype(np.float32)
    small = np.where(valid, depth, -_FAR).astype(np.float32)
    near = cv2.erode(big, kernel, borderType=cv2.BORDER_REPLICATE).astype(np.float64)
    far = cv2.dilate(small, kernel, borderType=cv2.BORDER_REPLICATE).astype(np.float64)
    edge = valid & (near < _FAR) & (far > -_FAR) & (far - near > jump)
    return edge, near, far


def apply_depth_noise(depth: np.ndarray, noise: DepthNoise, rng: np.random.Generator) -> np.ndarray:
    """A noisy copy (float32) of a clean metric depth image; 0/NaN/inf stay "no return" (0)."""
    d = np.asarray(depth)
    if d.ndim != 2:
        raise InputError(f"depth must be a 2-D image, got shape {d.shape}")
    if not noise.enabled:
        return np.array(d, dtype=np.float32, copy=True)
    d = d.astype(np.float64)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > 0)
    d = np.where(valid, d, 0.0)
    out = d.copy()
    if noise.flying_prob > 0:
        edge, near, far = edge_mask(d, valid, noise.edge_jump)
        fly = edge & (rng.random(d.shape) < noise.flying_prob)
        mix = rng.random(int(fly.sum()))
        out[fly] = near[fly] + mix * (far[fly] - near[fly])
    z2 = np.square(out)
    if noise.perlin_std > 0:
        out += noise.perlin_std * z2 * fractal_noise(d.shape, noise.perlin_cells, noise.perlin_octaves,
                                                      noise.perlin_persistence, rng)
    if noise.pixel_std > 0:
        out += noise.pixel_std * z2 * rng.standard_normal(d.shape)
    if noise.missing_fraction > 0:
        valid = valid & ~(rng.random(d.shape) < noise.missing_fraction)
    if noise.depth_unit > 0:
        out = np.round(out / noise.depth_unit) * noise.depth_unit
    out = np.where(valid & (out > 0), out, 0.0)
    return out.astype(np.float32)
