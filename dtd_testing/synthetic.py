"""A synthetic raw stereo rig (known K, distortion, R, T) looking at textured fronto-parallel planes.

Views are rendered by ray casting: every (distorted) pixel of each camera is
undistorted to a ray, the ray is intersected with the planes (nearest hit
wins) and the plane's own texture is sampled with ``cv2.remap`` at the hit's
plane coordinates, so both views see the same surface texture.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

WIDTH, HEIGHT = 640, 480


@dataclass(frozen=True)
class Plane:
    z: float  # depth in the left camera frame, metres
    x_range: tuple[float, float]  # extent at that depth (left camera frame), metres
    y_range: tuple[float, float]
    seed: int


@dataclass(frozen=True)
class Rig:
    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray  # X_right = R @ X_left + T
    T: np.ndarray
    size: tuple[int, int] = (WIDTH, HEIGHT)
    fisheye: bool = False  # D1/D2 are OpenCV fisheye (equidistant) coefficients k1..k4


def default_rig() -> Rig:
    K1 = np.array([[600.0, 0, 322.0], [0, 600.0, 238.0], [0, 0, 1]])
    K2 = np.array([[603.0, 0, 317.0], [0, 602.0, 243.0], [0, 0, 1]])
    D1 = np.array([-0.08, 0.02, 0.0005, -0.0003, 0.0])
    D2 = np.array([-0.06, 0.015, -0.0004, 0.0002, 0.0])
    R = cv2.Rodrigues(np.array([0.004, -0.012, 0.003]))[0]
    T = np.array([-0.20, 0.003, 0.002])
    return Rig(K1, D1, K2, D2, R, T)


#: background wall plus two nearer boards (disparities ~20, ~30 and ~55 px)
PLANES = (
    Plane(2.2, (-0.55, 0.05), (-0.35, 0.30), seed=1),
    Plane(4.0, (0.15, 1.6), (-0.9, 0.6), seed=2),
    Plane(6.0, (-20, 20), (-20, 20), seed=3),
)


def _texture(seed: int, size: int = 1024) -> np.ndarray:
    rng = np.random.default_rng(seed)
    tex = np.zeros((size, size), np.float32)
    for cells in (16, 64, 256):  # multi-scale noise
        small = rng.random((cells, cells)).astype(np.float32)
        tex += cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC) / cells ** 0.3
    tex = cv2.GaussianBlur(tex, (0, 0), 1.0)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    return (40 + 180 * tex).astype(np.float32)


def fisheye_rig() -> Rig:
    """The default rig's geometry with equidistant lenses (about 12 % radial compression at the corners)."""
    rig = default_rig()
    return Rig(rig.K1, np.array([0.02, -0.01, 0.003, -0.001]), rig.K2, np.array([0.015, -0.008, 0.002, 0.0]),
               rig.R, rig.T, fisheye=True)


def rational_rig() -> Rig:
    """The default rig with 8-coefficient (rational polynomial: k1 k2 p1 p2 k3 k4 k5 k6) distortion."""
    rig = default_rig()
    return Rig(rig.K1, np.array([-0.08, 0.02, 0.0005, -0.0003, 0.001, 0.02, -0.005, 0.001]), rig.K2,
               np.array([-0.06, 0.015, -0.0004, 0.0002, 0.0, -0.015, 0.004, 0.0]), rig.R, rig.T)


def _rays(K: np.ndarray, D: np.ndarray, size: tuple[int, int], fisheye: bool = False) -> np.ndarray:
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=1)[:, None, :]  # [N, 1, 2]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
    und = cv2.fisheye.undistortPoints(pts, K, D, criteria=crit) if fisheye else \
        cv2.undistortPoints(pts, K, D, None, None, None, crit)
    und = und.reshape(h, w, 2)  # [H, W, 2]
    return np.concatenate([und, np.ones((h, w, 1))], axis=2)  # [H, W, 3], z = 1


def cast(origin: np.ndarray, dirs: np.ndarray, planes=PLANES) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest plane hit of rays (left camera frame): (t, plane index, hit points [H, W, 3])."""
    h, w = dirs.shape[:2]
    best_t = np.full((h, w), np.inf)
    best_i = np.full((h, w), -1)
    for i, pl in enumerate(planes):
        t = (pl.z - origin[2]) / dirs[..., 2]
        p = origin + t[..., None] * dirs  # [H, W, 3]
        inside = (t > 0) & (p[..., 0] >= pl.x_range[0]) & (p[..., 0] <= pl.x_range[1]) \
            & (p[..., 1] >= pl.y_range[0]) & (p[..., 1] <= pl.y_range[1])
        better = inside & (t < best_t)
        best_t[better], best_i[better] = t[better], i
    return best_t, best_i, origin + best_t[..., None] * dirs


def render(K, D, R_cam, C_cam, size, planes=PLANES, fisheye: bool = False) -> np.ndarray:
    """uint8 gray view of a camera with rotation R_cam (X_cam = R_cam (X_left - C_cam))."""
    dirs = _rays(K, D, size, fisheye) @ R_cam  # camera rays in the left frame: R_cam^T d  [H, W, 3]
    _, idx, pts = cast(C_cam, dirs, planes)
    img = np.zeros(idx.shape, np.float32)
    for i, pl in enumerate(planes):
        texel = pl.z / 600.0 * 0.7  # metres per texel (same in both views): finer than a pixel
        tex = _texture(pl.seed)
        mx = ((pts[..., 0] - pl.x_range[0]) / texel) % (tex.shape[1] - 1)
        my = ((pts[..., 1] - pl.y_range[0]) / texel) % (tex.shape[0] - 1)
        sampled = cv2.remap(tex, mx.astype(np.float32), my.astype(np.float32), cv2.INTER_LINEAR)
        img[idx == i] = sampled[idx == i]
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def render_pair(rig: Rig) -> tuple[np.ndarray, np.ndarray]:
    left = render(rig.K1, rig.D1, np.eye(3), np.zeros(3), rig.size, fisheye=rig.fisheye)
    C_right = -rig.R.T @ rig.T  # right camera centre in the left frame
    right = render(rig.K2, rig.D2, rig.R, C_right, rig.size, fisheye=rig.fisheye)
    return left, right


def stereo_rectify(rig: Rig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(R1, R2, P1, P2) of OpenCV's rectification (CALIB_ZERO_DISPARITY, alpha/balance 0; fisheye for fisheye rigs)."""
    if rig.fisheye:
        return cv2.fisheye.stereoRectify(rig.K1, rig.D1, rig.K2, rig.D2, rig.size, rig.R, rig.T.reshape(3, 1),
                                         flags=cv2.CALIB_ZERO_DISPARITY, newImageSize=rig.size, balance=0.0,
                                         fov_scale=1.0)[:4]
    return cv2.stereoRectify(rig.K1, rig.D1, rig.K2, rig.D2, rig.size, rig.R, rig.T.reshape(3, 1),
                             flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)[:4]


def true_rectified_depth(rig: Rig) -> tuple[np.ndarray, np.ndarray]:
    """Depth along the rectified left axis for each rectified pixel, and the plane index there."""
    R1, _, P1, _ = stereo_rectify(rig)
    w, h = rig.size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rect = np.stack([u, v, np.ones_like(u)], axis=2) @ np.linalg.inv(P1[:, :3]).T  # rays, rectified frame
    dirs = rect @ R1  # R1^T d: rays in the left camera frame  [H, W, 3]
    _, idx, pts = cast(np.zeros(3), dirs)
    z_rect = pts @ R1[2]  # third row of R1 . X  [H, W]
    return z_rect, idx


def write_opencv_yaml(path, rig: Rig, *, t_scale: float = 1.0, units: str | None = None) -> None:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_size", np.array(rig.size, np.int32).reshape(1, 2))
    fs.write("K1", rig.K1)
    fs.write("D1", rig.D1.reshape(1, -1))
    fs.write("K2", rig.K2)
    fs.write("D2", rig.D2.reshape(1, -1))
    fs.write("R", rig.R)
    fs.write("T", rig.T.reshape(3, 1) * t_scale)
    if units:
        fs.write("T_units", units)
    fs.release()


def camera_infos(rig: Rig) -> list[dict]:
    """Left/right ROS 2 CameraInfo fields (k, d, r, p, ...) of the raw rig, as camera_calibration computes them."""
    R1, R2, P1, P2 = stereo_rectify(rig)
    model = "equidistant" if rig.fisheye else "rational_polynomial" if np.size(rig.D1) == 8 else "plumb_bob"
    return [dict(k=K.ravel().tolist(), d=np.ravel(D).tolist(), r=R.ravel().tolist(), p=P.ravel().tolist(),
                 distortion_model=model, width=rig.size[0], height=rig.size[1])
            for K, D, R, P in ((rig.K1, rig.D1, R1, P1), (rig.K2, rig.D2, R2, P2))]


def _yaml_matrix(name: str, values, rows: int, cols: int) -> str:
    return f"{name}:\n  rows: {rows}\n  cols: {cols}\n  data: [{', '.join(repr(float(v)) for v in values)}]\n"


def write_ros_yaml(left_path, right_path, rig: Rig) -> None:
    """The rig as a ROS camera_calibration YAML pair (one file per camera)."""
    for path, name, info in zip((left_path, right_path), ("left", "right"), camera_infos(rig)):
        text = (f"image_width: {info['width']}\nimage_height: {info['height']}\ncamera_name: {name}\n"
                + _yaml_matrix("camera_matrix", info["k"], 3, 3) + f"distortion_model: {info['distortion_model']}\n"
                + _yaml_matrix("distortion_coefficients", info["d"], 1, len(info["d"]))
                + _yaml_matrix("rectification_matrix", info["r"], 3, 3)
                + _yaml_matrix("projection_matrix", info["p"], 3, 4))
        Path(path).write_text(text)


def write_kalibr(path, rig: Rig) -> None:
    """The rig as a Kalibr camchain.yaml (radtan k1 k2 p1 p2, or equidistant k1..k4 for fisheye rigs)."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rig.R, rig.T  # cam1 from cam0
    lines = []
    for name, K, D in (("cam0", rig.K1, rig.D1), ("cam1", rig.K2, rig.D2)):
        lines.append(f"{name}:")
        if name == "cam1":
            lines += ["  T_cn_cnm1:"] + [f"  - [{', '.join(repr(float(v)) for v in row)}]" for row in T]
        lines += ["  camera_model: pinhole", f"  cam_overlaps: [{1 if name == 'cam0' else 0}]",
                  f"  distortion_coeffs: [{', '.join(repr(float(v)) for v in np.ravel(D)[:4])}]",
                  f"  distortion_model: {'equidistant' if rig.fisheye else 'radtan'}",
                  f"  intrinsics: [{', '.join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))}]",
                  f"  resolution: [{rig.size[0]}, {rig.size[1]}]", f"  rostopic: /{name}/image_raw"]
    Path(path).write_text("\n".join(lines) + "\n")
