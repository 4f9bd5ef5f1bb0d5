"""Synthetic rectified stereo pairs with exact ground-truth disparity.

A scene is a stack of planar layers seen by a rectified pair: a slanted background plane that
covers the whole view (disparity growing towards the bottom, like a road) and a few textured
objects (rotated rectangles and ellipses), each fronto-parallel or gently slanted. A layer's
disparity is a plane in left-image coordinates, ``d(x, y) = a + b x + c y``, and its texture is
painted on the surface, so both views see the same texture: the left view samples it at
``(x, y)``, the right view at the surface point ``x_l`` that projects to right column ``x_r``,
i.e. the solution of ``x_l - d(x_l, y) = x_r``. Each view is ray-cast with a z-buffer (the
largest disparity, i.e. the nearest layer, wins), so occlusions are right in both views.

Disparity: float32 pixels, positive, left-referenced (left pixel x matches right pixel x - d),
the runtime's convention. Everything is deterministic from the seed.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from dtd_runtime.errors import UsageError


@dataclass(frozen=True)
class SyntheticPair:
    """One rendered pair. ``left``, ``right``: float32 RGB in [0, 1] of shape (3, H, W);
    ``disp``: float32 (H, W) ground truth in pixels (positive, left-referenced); ``valid``: bool
    (H, W), True where the left pixel is visible in the right view (not occluded, in view);
    ``labels``, ``labels_right``: int32 (H, W), index of the layer each view sees (0 = the
    background)."""

    left: np.ndarray
    right: np.ndarray
    disp: np.ndarray
    valid: np.ndarray
    labels: np.ndarray
    labels_right: np.ndarray


@dataclass(frozen=True)
class _Layer:
    a: float  # d(x, y) = a + b x + c y, in left-image pixels
    b: float
    c: float
    shape: str  # "all", "rect" or "ellipse"
    cx: float
    cy: float
    sx: float  # half sizes along the rotated axes
    sy: float
    angle: float
    texture: np.ndarray  # float32 (H, W + 2 M, 3), column j is surface column x = j - M

    def disparity(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return self.a + self.b * x + self.c * y

    def covers(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        if self.shape == "all":
            return np.ones(np.broadcast(x, y).shape, bool)
        cos, sin = math.cos(self.angle), math.sin(self.angle)
        u = (cos * (x - self.cx) + sin * (y - self.cy)) / self.sx
        v = (-sin * (x - self.cx) + cos * (y - self.cy)) / self.sy
        if self.shape == "rect":
            return (np.abs(u) <= 1) & (np.abs(v) <= 1)
        return u * u + v * v <= 1

    def surface_x(self, xr: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Left-image (surface) column seen at right column ``xr``: x - d(x, y) = xr."""
        return (xr + self.a + self.c * y) / (1 - self.b)


def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    return cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)


def _unit(img: np.ndarray) -> np.ndarray:
    """Zero mean, unit standard deviation (per channel for 3-D arrays)."""
    axes = (0, 1)
    return (img - img.mean(axes)) / (img.std(axes) + 1e-6)


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A strongly textured RGB pattern, float32 (h, w, 3) in [0, 1]."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)  # [h, w] each
    base = rng.uniform(0.25, 0.75, 3).astype(np.float32)  # [3]
    kind = rng.integers(4)
    if kind == 0:  # smoothed noise
        pattern = _unit(_blur(rng.standard_normal((h, w)).astype(np.float32), rng.uniform(1.0, 2.5)))
    elif kind == 1:  # rotated checker, lightly blurred against aliasing
        cell, ang = rng.uniform(5, 14), rng.uniform(0, math.pi)
        u = (math.cos(ang) * xs + math.sin(ang) * ys) / cell
        v = (-math.sin(ang) * xs + math.cos(ang) * ys) / cell
        pattern = _blur(((np.floor(u) + np.floor(v)) % 2 * 2 - 1).astype(np.float32), 0.8)
    elif kind == 2:  # blobs: signed impulses blurred at a few radii
        pattern = np.zeros((h, w), np.float32)
        for radius in (2.0, 3.5, 6.0):
            impulses = np.zeros((h, w), np.float32)
            n = max(1, int(h * w / (60 * radius * radius)))
            impulses[rng.integers(0, h, n), rng.integers(0, w, n)] = rng.choice([-1.0, 1.0], n)
            pattern += _unit(_blur(impulses, radius))
        pattern = _unit(pattern)
    else:  # sum of oriented sinusoids
        pattern = np.zeros((h, w), np.float32)
        for _ in range(3):
            ang, lam, ph = rng.uniform(0, math.pi), rng.uniform(6, 20), rng.uniform(0, 2 * math.pi)
            pattern += np.sin(2 * math.pi * (math.cos(ang) * xs + math.sin(ang) * ys) / lam + ph)
        pattern = _unit(pattern)
    colour = rng.uniform(-1, 1, 3).astype(np.float32)  # [3], direction of the pattern in RGB
    colour /= np.abs(colour).max() + 1e-6
    fine = _unit(_blur(rng.standard_normal((h, w, 3)).astype(np.float32), 1.0))  # [h, w, 3]
    tex = base + 0.22 * pattern[..., None] * colour + 0.06 * fine  # [h, w, 3]
    return np.clip(tex, 0.0, 1.0).astype(np.float32)


def _scene(rng: np.random.Generator, h: int, w: int, min_disp: float, max_disp: float,
           n_objects: int, margin: int) -> list[_Layer]:
    span = max_disp - min_disp
    tw = w + 2 * margin
    # background plane: disparity grows from the top row to the bottom row, slight tilt in x
    tilt = rng.uniform(-1, 1) * 0.05 * span  # disparity change across the width
    d_top = min_disp + abs(tilt) / 2 + rng.uniform(0, 0.15) * span
    d_bottom = d_top + rng.uniform(0.1, 0.4) * span
    b = tilt / w
    c = (d_bottom - d_top) / max(h - 1, 1)
    layers = [_Layer(d_top - b * w / 2, b, c, "all", 0, 0, 1, 1, 0, _texture(rng, h, tw))]
    for _ in range(n_objects):
        sx, sy = rng.uniform(0.08, 0.25) * w, rng.uniform(0.1, 0.35) * h
        cx, cy = rng.uniform(-0.1, 1.1) * w, rng.uniform(0.0, 1.0) * h
        d0 = rng.uniform(min_disp + 0.1 * span, max_disp)
        # slant small enough that d stays in [min_disp, max_disp] over the shape
        room = min(d0 - min_disp, max_disp - d0, 0.2 * span) / math.hypot(sx, sy)
        ob, oc = (rng.uniform(-1, 1, 2) * room / 2) if rng.random() < 0.5 else (0.0, 0.0)
        ob = float(np.clip(ob, -0.2, 0.2))
        layers.append(_Layer(d0 - ob * cx - oc * cy, ob, float(oc), str(rng.choice(["rect", "ellipse"])),
                             cx, cy, sx, sy, rng.uniform(0, math.pi), _texture(rng, h, tw)))
    return layers


def _zbuffer(layers: list[_Layer], x_of, y: np.ndarray):
    """Nearest covering layer per pixel. ``x_of(layer)`` gives the surface column to test.

    Returns (label int32, disparity float32, surface x float32), each of the shape of ``y``.
    """
    best_d = np.full(y.shape, -np.inf, np.float64)
    label = np.zeros(y.shape, np.int32)
    surf = np.zeros(y.shape, np.float64)
    for k, layer in enumerate(layers):
        xs = x_of(layer)
        d = layer.disparity(xs, y)
        win = layer.covers(xs, y) & (d > best_d)
        best_d = np.where(win, d, best_d)
        surf = np.where(win, xs, surf)
        label = np.where(win, k, label)
    return label, best_d, surf


def _shade(layers: list[_Layer], label: np.ndarray, surf_x: np.ndarray, y: np.ndarray, margin: int) -> np.ndarray:
    """Sample each pixel's layer texture at (surface x, y); returns float32 (3, H, W)."""
    out = np.zeros(label.shape + (3,), np.float32)
    map_x = (surf_x + margin).astype(np.float32)
    map_y = y.astype(np.float32)
    for k, layer in enumerate(layers):
        sel = label == k
        if sel.any():
            sampled = cv2.remap(layer.texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            out[sel] = sampled[sel]
    return np.ascontiguousarray(out.transpose(2, 0, 1))  # [3, H, W]


def _check_args(height: int, width: int, min_disp: float, max_disp: float, n_objects: tuple[int, int]) -> None:
    if height < 8 or width < 8:
        raise UsageError(f"synthetic pairs need at least 8x8 pixels, got {height}x{width}")
    if not 0 <= min_disp < max_disp < width / 2:
        raise UsageError(f"need 0 <= min_disp < max_disp < width/2, got {min_disp}, {max_disp} at width {width}")
    if not 0 <= n_objects[0] <= n_objects[1]:
        raise UsageError(f"n_objects must be an inclusive range (lo, hi) with 0 <= lo <= hi, got {n_objects}")


def render_pair(height: int = 192, width: int = 320, *, seed: int | list[int] = 0, min_disp: float = 2.0,
                max_disp: float = 24.0, n_objects: tuple[int, int] = (3, 6)) -> SyntheticPair:
    """Render one synthetic pair of ``height`` x ``width`` (see the module docstring).

    Disparities lie in [min_disp, max_disp] pixels; ``n_objects`` is the inclusive range of the
    number of foreground objects. ``seed`` is anything ``np.random.default_rng`` accepts.
    """
    _check_args(height, width, min_disp, max_disp, n_objects)
    rng = np.random.default_rng(seed)
    margin = int(math.ceil(max_disp)) + 2
    layers = _scene(rng, height, width, min_disp, max_disp, int(rng.integers(n_objects[0], n_objects[1] + 1)), margin)
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)  # [H, W] each

    label_l, disp, surf_l = _zbuffer(layers, lambda layer: x, y)
    label_r, _, surf_r = _zbuffer(layers, lambda layer: layer.surface_x(x, y), y)
    left = _shade(layers, label_l, surf_l, y, margin)
    right = _shade(layers, label_r, surf_r, y, margin)

    # left pixel is matched when its own layer is the nearest one at right column x - d
    xr = x - disp
    label_seen, _, _ = _zbuffer(layers, lambda layer: layer.surface_x(xr, y), y)
    valid = (label_seen == label_l) & (xr >= 0)
    return SyntheticPair(left, right, disp.astype(np.float32), valid, label_l, label_r)


# ---------------------------------------------------------------------------------------------
# night rendering

LIGHTINGS = ("day", "night", "mixed")


def _glare(h: int, w: int, points: np.ndarray, rng: np.random.Generator, colours: np.ndarray,
           radii: np.ndarray) -> np.ndarray:
    """Point lights at ``points`` (N, 2) = (x, y) px: a saturated core, a wide halo and a faint
    horizontal streak each; float32 (h, w, 3) of added radiance."""
    out = np.zeros((h, w, 3), np.float32)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)  # [h, w] each
    for (px, py), colour, r in zip(points, colours, radii):
        d2 = (xs - px) ** 2 + (ys - py) ** 2  # [h, w]
        core = np.exp(-d2 / (2 * r * r))
        halo = 0.25 * np.exp(-np.sqrt(d2) / (4 * r))
        streak = 0.08 * np.exp(-((ys - py) ** 2) / (2 * (0.6 * r) ** 2) - np.abs(xs - px) / (12 * r))
        out += (3.0 * core + halo + streak)[..., None] * colour  # [h, w, 3]
    return out


def _sensor(img: np.ndarray, exposure: float, gain: float, read_noise: float, rng: np.random.Generator) -> np.ndarray:
    """Low exposure, shot and read noise amplified by ``gain``, clipped and quantised to 8 bits."""
    signal = img * exposure  # [H, W, 3], radiance times exposure in [0, 1] units
    sigma = np.sqrt(np.maximum(signal, 0) / 400.0 + read_noise**2)  # shot noise ~ 400 e- at full scale
    noisy = gain * (signal + sigma * rng.standard_normal(signal.shape).astype(np.float32))
    return (np.round(np.clip(noisy, 0.0, 1.0) * 255.0) / 255.0).astype(np.float32)


def render_night(pair: SyntheticPair, seed: int | list[int] = 0) -> SyntheticPair:
    """The same scene at night: a dark sky without texture where the background (layer 0) lies
    above a horizon row, point lights with glare on visible surfaces, low exposure, sensor gain and
    noise (independent per view), 8-bit quantisation. ``disp``, ``valid`` and the labels are the
    day pair's: the geometry does not change. Deterministic from ``seed``."""
    seed_list = list(seed) if isinstance(seed, (list, tuple)) else [int(seed)]
    rng = np.random.default_rng(seed_list + [0x4E16])  # a stream of its own, apart from the scene's
    _, h, w = pair.left.shape
    horizon = rng.uniform(0.2, 0.4) * h
    sky_colour = rng.uniform(0.02, 0.06) * np.array([0.8, 0.9, 1.2], np.float32)  # [3], dark blue
    y = np.arange(h, dtype=np.float32)[:, None]  # [H, 1]
    n_lights = int(rng.integers(3, 9))
    cand = np.argwhere(pair.valid & ((pair.labels > 0) | (y >= horizon)))  # [M, 2] (y, x), not in the sky
    cand = cand[rng.choice(len(cand), size=min(n_lights, len(cand)), replace=False)] if len(cand) else cand
    pts_l = np.stack([cand[:, 1], cand[:, 0]], 1).astype(np.float32)  # [N, 2] (x, y) in the left view
    pts_r = pts_l - np.stack([pair.disp[cand[:, 0], cand[:, 1]], np.zeros(len(cand))], 1).astype(np.float32)
    colours = rng.uniform(0.7, 1.0, (len(cand), 3)).astype(np.float32) * np.array([1.0, 0.85, 0.6], np.float32)
    radii = rng.uniform(1.0, 2.5, len(cand)).astype(np.float32)
    exposure, gain = rng.uniform(0.08, 0.2), rng.uniform(1.0, 2.0)
    read_noise = rng.uniform(0.002, 0.006)
    views = []
    for img, labels, pts in ((pair.left, pair.labels, pts_l), (pair.right, pair.labels_right, pts_r)):
        hwc = img.transpose(1, 2, 0).copy()  # [H, W, 3]
        sky = (labels == 0) & (y < horizon)  # [H, W]
        hwc[sky] = sky_colour / 0.15  # radiance that the exposure maps to the sky colour
        hwc = hwc + _glare(h, w, pts, rng, colours, radii) / 0.15
        views.append(np.ascontiguousarray(_sensor(hwc, exposure, gain, read_noise, rng).transpose(2, 0, 1)))
    return SyntheticPair(views[0], views[1], pair.disp, pair.valid, pair.labels, pair.labels_right)


def quantize_pair(pair: SyntheticPair) -> SyntheticPair:
    """Images rounded to 8 bits (k / 255 in float32, what a PNG round trip gives)."""
    q = [(np.round(np.clip(v, 0, 1) * 255).astype(np.uint8).astype(np.float32) / np.float32(255)) for v in (pair.left, pair.right)]
    return SyntheticPair(q[0], q[1], pair.disp, pair.valid, pair.labels, pair.labels_right)


def write_cases(root, dataset: "SyntheticStereo", focal_px: float, baseline_m: float) -> list[str]:
    """Write every pair of ``dataset`` as a case folder ``root/<name>/`` in the layout ``dtd-eval``
    reads: ``left.png``, ``right.png`` (8-bit RGB), ``disp_gt.pfm`` (float32 pixels, positive,
    left-referenced; inf where the left pixel is occluded or out of the right view) and
    ``manifest.json`` (GT format and fx / baseline, so the depth metrics are defined:
    Z = fx * baseline / d). Returns the case names."""
    from pathlib import Path

    from dtd_runtime.io.files import write_bytes_atomic
    from dtd_runtime.io.outputs import encode_pfm

    names = []
    for i in range(len(dataset)):
        item = dataset[i]
        folder = Path(root) / item["name"]
        folder.mkdir(parents=True, exist_ok=True)
        for view in ("left", "right"):
            rgb = np.round(item[view].numpy().transpose(1, 2, 0) * 255).astype(np.uint8)  # [H, W, 3]
            ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            assert ok
            write_bytes_atomic(folder / f"{view}.png", png.tobytes())
        gt = np.where(item["valid"][0].numpy(), item["disp"][0].numpy(), np.inf).astype(np.float32)  # [H, W]
        write_bytes_atomic(folder / "disp_gt.pfm", encode_pfm(gt))
        manifest = {"case": item["name"], "dataset": "export.synthetic held-back set", "seed": dataset.seed,
                    "lighting": "night" if dataset.is_night(i) else "day",
                    "files": {"left": {"file": "left.png"}, "right": {"file": "right.png"}, "gt": {"file": "disp_gt.pfm"}},
                    "ground_truth": {"format": "pfm_float32", "units": "disparity px, left-referenced; inf invalid"},
                    "calibration": {"fx_px": float(focal_px), "baseline_m": float(baseline_m), "doffs_px": 0.0}}
        write_bytes_atomic(folder / "manifest.json", (json.dumps(manifest, indent=1) + "\n").encode())
        names.append(item["name"])
    return names


class SyntheticStereo(torch.utils.data.Dataset):
    """``n`` synthetic pairs; item ``i`` is rendered from ``(seed, i)`` and does not depend on
    the order of access.

    Items are dicts: ``left``, ``right`` float32 (3, H, W) in [0, 1]; ``disp`` float32
    (1, H, W) in pixels (positive, left-referenced); ``valid`` bool (1, H, W); ``name`` str.
    A 192x320 pair takes about 0.1 s to render on one core; ``cache=True`` keeps rendered items
    in memory (about 1.8 MB each at 192x320, per process: each DataLoader worker has its own).
    ``lighting``: "day", "night" (every pair through :func:`render_night`) or "mixed" (odd
    indices at night); the name says which (``..._day``/``..._night``). ``quantize``: images
    rounded to 8 bits, exactly what :func:`write_cases` stores as PNG.
    """

    def __init__(self, n: int, height: int = 192, width: int = 320, seed: int = 0, max_disp: float = 24.0,
                 min_disp: float = 2.0, n_objects: tuple[int, int] = (3, 6), cache: bool = False,
                 lighting: str = "day", quantize: bool = False) -> None:
        if n < 1:
            raise UsageError(f"SyntheticStereo needs n >= 1 pairs, got {n}")
        if lighting not in LIGHTINGS:
            raise UsageError(f"lighting={lighting!r}, expected one of {LIGHTINGS}")
        self.lighting, self.quantize = lighting, bool(quantize)
        _check_args(height, width, min_disp, max_disp, n_objects)
        self.n, self.height, self.width, self.seed = int(n), int(height), int(width), int(seed)
        self.min_disp, self.max_disp, self.n_objects = float(min_disp), float(max_disp), tuple(n_objects)
        self._cache: dict[int, dict] | None = {} if cache else None

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < self.n:
            raise IndexError(f"index {index} out of range for {self.n} synthetic pairs")
        if self._cache is not None and index in self._cache:
            return dict(self._cache[index])
        pair = render_pair(self.height, self.width, seed=[self.seed, int(index)], min_disp=self.min_disp,
                           max_disp=self.max_disp, n_objects=self.n_objects)
        night = self.is_night(index)
        if night:
            pair = render_night(pair, seed=[self.seed, int(index)])
        if self.quantize:
            pair = quantize_pair(pair)
        item = {
            "left": torch.from_numpy(pair.left),  # [3, H, W]
            "right": torch.from_numpy(pair.right),  # [3, H, W]
            "disp": torch.from_numpy(pair.disp)[None],  # [1, H, W], pixels
            "valid": torch.from_numpy(pair.valid)[None],  # [1, H, W]
            "name": f"synthetic_{self.seed}_{index:06d}" + ("_night" if night else "_day" if self.lighting != "day" else ""),
        }
        if self._cache is not None:
            self._cache[index] = item
        return dict(item)

    def is_night(self, index: int) -> bool:
        """Whether item ``index`` is rendered at night."""
        return self.lighting == "night" or (self.lighting == "mixed" and index % 2 == 1)
