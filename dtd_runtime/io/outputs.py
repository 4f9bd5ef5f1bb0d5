"""Output encoders: arrays in, file bytes out (written by the caller with
:func:`dtd_runtime.io.write_bytes_atomic` or :func:`dtd_runtime.io.write_files_atomic`).

- :func:`encode_npy`: ``.npy`` (no pickles);
- :func:`encode_disparity_png16`: KITTI's uint16 PNG, disparity x 256, 0 invalid;
- :func:`encode_mask_png`: uint8 PNG, 255 valid;
- :func:`encode_preview_png` / :func:`colorize_disparity`: MAGMA colour-mapped disparity;
- :func:`encode_pfm`: little-endian PFM, float32;
- :func:`point_cloud` and :func:`encode_ply`: coloured points from depth, PLY binary or ASCII.

Disparities are float32 pixels, positive, left-referenced, 0 where invalid; depth in metres.
"""

from __future__ import annotations

import io
from typing import Any, Sequence

import cv2
import numpy as np

from dtd_runtime.errors import InputError, OutputError, UsageError


def _float_map(array: object, what: str) -> np.ndarray:
    """A numeric (H, W) array as float64; :class:`OutputError` otherwise (these are outputs being written)."""
    try:
        arr = np.asarray(array, np.float64)
    except (TypeError, ValueError):
        raise OutputError(f"{what}: expected a numeric (H, W) array, got {type(array).__name__}") from None
    if arr.ndim != 2:
        raise OutputError(f"{what}: expected shape (H, W), got {arr.shape}")
    return arr


def _encode(ext: str, image: np.ndarray) -> bytes:
    if image.ndim not in (2, 3) or image.size == 0:
        raise OutputError(f"cannot encode an image of shape {image.shape} as {ext} (expected (H, W) or (H, W, C))")
    try:
        ok, buf = cv2.imencode(ext, image)
    except cv2.error:
        ok = False
    if not ok:
        raise OutputError(f"cannot encode a {image.dtype} image of shape {image.shape} as {ext}")
    return buf.tobytes()


def encode_disparity_png16(disp: np.ndarray, mask: np.ndarray | None = None) -> bytes:
    """KITTI convention: uint16 = round(px * 256), clipped to [1, 65535] where valid, 0 where invalid."""
    d = _float_map(disp, "disparity")
    valid = np.isfinite(d) & (d > 0)
    if mask is not None:
        valid &= np.asarray(mask, bool)
    out = np.zeros(d.shape, np.uint16)
    out[valid] = np.clip(np.round(d[valid] * 256.0), 1, 65535).astype(np.uint16)
    return _encode(".png", out)


def encode_mask_png(mask: np.ndarray) -> bytes:
    """uint8 PNG, 255 where valid, 0 elsewhere."""
    return _encode(".png", np.asarray(mask, bool).astype(np.uint8) * 255)


def colorize_disparity(disp: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """BGR uint8 preview: MAGMA over disparity (proportional to inverse depth), near = bright.

    Scaled between the 2nd and 98th percentiles of the valid disparities;
    invalid pixels are black.
    """
    d = _float_map(disp, "disparity").astype(np.float32)
    if np.shape(mask) != d.shape:
        raise OutputError(f"mask of shape {np.shape(mask)} does not match the disparity's {d.shape}")
    m = np.asarray(mask, bool) & np.isfinite(d)
    lo, hi = np.percentile(d[m], [2, 98]) if m.any() else (0.0, 1.0)
    scaled = np.clip((np.where(m, d, lo) - lo) / max(hi - lo, 1e-6), 0, 1)
    img = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)  # [H, W, 3] BGR
    img[~m] = 0
    return img


def encode_preview_png(disp: np.ndarray, mask: np.ndarray) -> bytes:
    """Colour-mapped preview PNG, see :func:`colorize_disparity`."""
    return _encode(".png", colorize_disparity(disp, mask))


def encode_npy(array: np.ndarray) -> bytes:
    """``.npy`` bytes (no pickles)."""
    buf = io.BytesIO()
    np.save(buf, np.asarray(array), allow_pickle=False)
    return buf.getvalue()


def point_cloud(depth: np.ndarray, fx: float, cx: float, cy: float,
                colors: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Points (N, 3) float32 in metres (x right, y down, z forward) of the pixels with depth > 0.

    ``colors``: float RGB [0, 1] of shape (H, W, 3) -> (N, 3) uint8, else None.
    """
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float32)
    pts = np.stack([(u - cx) * z / fx, (v - cy) * z / fx, z], axis=1).astype(np.float32)  # [N, 3]
    rgb = None if colors is None else np.clip(colors[v, u] * 255 + 0.5, 0, 255).astype(np.uint8)  # [N, 3]
    return pts, rgb


def encode_ply(points: np.ndarray, colors: np.ndarray | None = None, *, binary: bool = True) -> bytes:
    """PLY bytes (binary little-endian or ASCII) with float x, y, z and optional uchar red, green, blue."""
    points = np.asarray(points, np.float32)
    n = len(points)
    if points.ndim != 2 or points.shape[1] != 3 or (colors is not None and np.shape(colors) != (n, 3)):
        raise OutputError(f"PLY needs points (N, 3) and colours (N, 3), got {points.shape} and "
                          f"{None if colors is None else np.shape(colors)}")
    props = ["property float x", "property float y", "property float z"]
    if colors is not None:
        props += ["property uchar red", "property uchar green", "property uchar blue"]
    fmt = "binary_little_endian" if binary else "ascii"
    header = "\n".join(["ply", f"format {fmt} 1.0", f"element vertex {n}", *props, "end_header"]) + "\n"
    if binary:
        fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
        if colors is not None:
            fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        rec = np.empty(n, dtype=fields)
        rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
        if colors is not None:
            rec["red"], rec["green"], rec["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
        return header.encode("ascii") + rec.tobytes()
    rows = [" ".join(f"{v:.6g}" for v in p) + ("" if colors is None else " %d %d %d" % tuple(colors[i]))
            for i, p in enumerate(points)]
    return (header + "".join(r + "\n" for r in rows)).encode("ascii")


def encode_pfm(array: np.ndarray) -> bytes:
    """Encode float32 (H, W) or (H, W, 3) as little-endian PFM bytes."""
    arr = np.asarray(array, dtype=np.float32)
    if arr.ndim == 2:
        kind = b"Pf"
    elif arr.ndim == 3 and arr.shape[2] == 3:
        kind = b"PF"
    else:
        raise InputError(f"PFM holds (H, W) or (H, W, 3) arrays, got shape {arr.shape}")
    header = kind + b"\n%d %d\n-1.0\n" % (arr.shape[1], arr.shape[0])
    return header + np.flipud(arr).astype("<f4").tobytes()


#: the outputs of one pair dtd-infer and dtd-batch can write (``--save``)
SAVE_CHOICES = ("npy", "depth", "png16", "preview", "mask", "ply")
DEFAULT_SAVE = ("npy", "depth", "png16", "preview", "mask")


def parse_save(text: str | None, calibrated: bool) -> tuple[str, ...]:
    """The outputs a ``--save`` value asks for (default: DEFAULT_SAVE, without depth when uncalibrated)."""
    if text is None:
        return DEFAULT_SAVE if calibrated else tuple(s for s in DEFAULT_SAVE if s != "depth")
    items = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in items if s not in SAVE_CHOICES]
    if bad or not items:
        raise UsageError(f"--save {text!r}: unknown output {', '.join(bad) or '(none)'}; choose among {','.join(SAVE_CHOICES)}")
    if not calibrated and ("depth" in items or "ply" in items):
        raise UsageError("--save depth/ply needs a calibration (--calib FILE or --focal F --baseline B)")
    return items


def encode_outputs(stem: str, result: Any, save: Sequence[str], calibration: Any,
                   *, ply_binary: bool = True) -> dict[str, bytes]:
    """File name -> bytes for the requested outputs of one pair (a StereoResult; PLY colours: ``result.left_rgb``):
    what dtd-infer and dtd-batch write. Disparity in px (positive, left-referenced), depth in metres, 0 invalid."""
    files: dict[str, bytes] = {}
    if "npy" in save:
        files[f"{stem}_disparity.npy"] = encode_npy(result.disparity)
    if "depth" in save and result.depth is not None:
        files[f"{stem}_depth.npy"] = encode_npy(result.depth)
    if "png16" in save:
        files[f"{stem}_disparity.png"] = encode_disparity_png16(result.disparity, result.mask)
    if "preview" in save:
        files[f"{stem}_preview.png"] = encode_preview_png(result.disparity, result.mask)
    if "mask" in save:
        files[f"{stem}_mask.png"] = encode_mask_png(result.mask)
    if "ply" in save and result.depth is not None and calibration is not None:
        h, w = result.depth.shape
        cx = calibration.cx if calibration.cx is not None else (w - 1) / 2
        cy = calibration.cy if calibration.cy is not None else (h - 1) / 2
        pts, rgb = point_cloud(result.depth, calibration.fx, cx, cy, result.left_rgb)
        files[f"{stem}_points.ply"] = encode_ply(pts, rgb, binary=ply_binary)
    return files
