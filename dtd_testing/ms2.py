"""A synthetic KAIST MS2 dataset: a rendered rectified rig with known depth, in MS2's folder layout.

:func:`write_ms2` writes ``sync_data/<seq>/rgb/img_left|img_right/<id>.png`` (640 x 480, RGB),
``sync_data/<seq>/calib.npy`` (an ``np.save`` of a dict, ``T_rgbR`` in millimetres, as MS2 ships
it), sparse GT depth ``proj_depth/<seq>/rgb/depth_filtered/<id>.png`` (uint16 = metres x 256, 0 where
there is none) and split files listing sequence names. The views are ray cast
(:func:`dtd_testing.synthetic.render`) from a rectified pinhole pair: identical intrinsics, the right
camera ``baseline`` metres to the right, so a point at depth Z has disparity fx * B / Z exactly.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Mapping, Sequence

import cv2
import numpy as np

from dtd_testing.synthetic import Plane, cast, render

WIDTH, HEIGHT = 640, 480
FX_PX = 600.0
BASELINE_M = 0.3
#: a near board, a middle board and a far wall (disparities 60, 22.5 and 9 px at fx 600 px, B 0.3 m)
PLANES = (
    Plane(3.0, (-1.4, 0.2), (-0.9, 0.6), seed=11),
    Plane(8.0, (0.6, 4.5), (-2.0, 1.6), seed=12),
    Plane(20.0, (-60.0, 60.0), (-60.0, 60.0), seed=13),
)


def intrinsics(fx: float = FX_PX) -> np.ndarray:
    """K of both rectified cameras (principal point at the image centre)."""
    return np.array([[fx, 0.0, WIDTH / 2 - 0.5], [0.0, fx, HEIGHT / 2 - 0.5], [0.0, 0.0, 1.0]])


@functools.lru_cache(maxsize=4)
def render_frame(fx: float = FX_PX, baseline_m: float = BASELINE_M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(left, right, depth): uint8 gray views (H, W) of :data:`PLANES` and the left view's true depth (m, float64)."""
    K = intrinsics(fx)
    size = (WIDTH, HEIGHT)
    no_distortion = np.zeros(5)
    left = render(K, no_distortion, np.eye(3), np.zeros(3), size, PLANES)
    right = render(K, no_distortion, np.eye(3), np.array([baseline_m, 0.0, 0.0]), size, PLANES)
    u, v = np.meshgrid(np.arange(WIDTH, dtype=np.float64), np.arange(HEIGHT, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / fx, (v - K[1, 2]) / fx, np.ones_like(u)], axis=2)  # [H, W, 3], z = 1
    depth, _, _ = cast(np.zeros(3), rays, PLANES)  # t along a z = 1 ray is the depth
    left.setflags(write=False)
    right.setflags(write=False)
    depth.setflags(write=False)
    return left, right, depth


def calib_dict(fx: float = FX_PX, baseline_m: float = BASELINE_M) -> dict[str, np.ndarray]:
    """What an MS2 calib.npy holds: K, R, T per modality (rgb, nir, thr), T in millimetres."""
    out = {}
    for m, scale in (("rgb", 1.0), ("nir", 0.9), ("thr", 0.4)):
        out[f"K_{m}L"] = intrinsics(fx * scale)
        out[f"R_{m}R"] = np.eye(3)
        out[f"T_{m}R"] = np.array([-baseline_m * 1000.0, 0.0, 0.0])
    return out


def sparse_depth_png(depth: np.ndarray, density: float, seed: int) -> np.ndarray:
    """uint16 GT as MS2 stores it: round(depth * 256) on a random ``density`` share of the pixels, 0 elsewhere."""
    keep = np.random.default_rng(seed).random(depth.shape) < density
    return np.where(keep, np.round(depth * 256.0), 0).astype(np.uint16)


def write_ms2(root: str | Path, sequences: Sequence[str] = ("night_a", "day_b"), frames: int = 2,
              splits: Mapping[str, Sequence[str]] | None = None, *, fx: float = FX_PX,
              baseline_m: float = BASELINE_M, density: float = 0.3) -> Path:
    """An MS2 root at ``root``: each sequence with ``frames`` frames (ids 000000, 000001, ...) of the
    rendered pair, its calib.npy and sparse GT; ``splits``: split file name -> sequence names
    (default ``test_night_list.txt`` listing the first sequence only). Returns the root."""
    root = Path(root)
    left, right, depth = render_frame(fx, baseline_m)
    splits = {"test_night_list.txt": sequences[:1]} if splits is None else splits
    for s, seq in enumerate(sequences):
        seq_dir = root / "sync_data" / seq
        gt_dir = root / "proj_depth" / seq / "rgb" / "depth_filtered"
        for d in (seq_dir / "rgb" / "img_left", seq_dir / "rgb" / "img_right", gt_dir):
            d.mkdir(parents=True, exist_ok=True)
        np.save(seq_dir / "calib.npy", calib_dict(fx, baseline_m), allow_pickle=True)
        for i in range(frames):
            name = f"{i:06d}.png"
            cv2.imwrite(str(seq_dir / "rgb" / "img_left" / name), cv2.cvtColor(left, cv2.COLOR_GRAY2BGR))
            cv2.imwrite(str(seq_dir / "rgb" / "img_right" / name), cv2.cvtColor(right, cv2.COLOR_GRAY2BGR))
            cv2.imwrite(str(gt_dir / name), sparse_depth_png(depth, density, seed=100 * s + i))
    for name, listed in splits.items():
        (root / name).write_text("".join(f"{seq}\n" for seq in listed))
    return root
