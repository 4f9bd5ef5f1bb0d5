"""Self-supervised training losses of Dusk Till Dawn, as the authors' ``train.py`` computes them.

Terms (all on [0, 1] RGB images, never ImageNet-normalised ones):

- photometric: the right image warped to the left by each predicted disparity, per pixel
  ``0.15 * mean_c |L - W| + 0.85 * mean_c clamp((1 - SSIM) / 2, 0, 1)``, then the mean;
- distance regulariser on the fine left nearest-neighbour distances ``p``:
  ``-mean((1 - p)^gamma * log(p + 1e-6))``;
- edge-aware smoothness of each disparity against the left image;
- ``total = sum(photo) + beta1 * distance + beta2 * sum(w_i * smooth_i)``.

This module holds the authors' method only. The terms we add to train our stand-in model (not
in the paper or the authors' code) are in :mod:`export.standin_losses`, and so is
:func:`~export.standin_losses.training_losses`, the loss ``dtd-train`` minimises (this one by
default).

Disparity units. Two named conventions (``units``):

- ``"reference"``: the authors'. The network output is read as depth = 100 / (disp + 1e-6) in
  baseline units with a unit baseline and the RobotCar intrinsics (fx = 245.761 at 320 px), so
  a disparity ``d`` shifts pixels by ``fx * d / 100`` (2.45761 * d at 320 px). The warp keeps the
  authors' half-pixel normalisation quirk. Parity with the recorded fixtures holds here.
- ``"pixels"``: the output is the disparity in pixels of the input image, positive,
  left-referenced (left pixel x matches right pixel x - d), warped exactly. A network trained
  this way outputs runtime-contract disparities directly.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from dtd_runtime.evaluation import robotcar
from dtd_runtime.errors import InputError, UsageError

#: the two disparity-unit conventions a loss (and a checkpoint) can be trained in
UNITS = ("reference", "pixels")

# RobotCar Bumblebee XB3 wide pair at 1280x960 (dtd_runtime.evaluation.robotcar), as the authors' RobotCar loader hard-codes it
ROBOTCAR_FX = robotcar.FX_PX  # px, fx = fy
ROBOTCAR_CX = robotcar.CX_PX  # px
ROBOTCAR_CY = robotcar.CY_PX  # px at 960 rows; the loader multiplies it by 4/5 for the 768 kept rows
ROBOTCAR_SIZE = robotcar.CROPPED_SIZE  # (H, W) after keeping the top 768 rows

#: depth = DEPTH_SCALE / (disp + DISP_EPS) in the reference convention
DEPTH_SCALE = robotcar.REFERENCE_DEPTH_SCALE  # 100
DISP_EPS = 1e-6
PROJECT_EPS = 1e-7  # added to z before the perspective division (authors' Project3D)
DISTANCE_EPS = 1e-6  # inside the log of the distance regulariser

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2
PHOTO_WEIGHTS = (0.15, 0.85)  # (L1, SSIM)
DEFAULT_SMOOTH_WEIGHTS = (1 / 8, 1 / 8, 1 / 4, 1 / 4)  # coarse, coarse, fine, final


def reference_intrinsics(height: int, width: int, batch: int = 1, *, dtype=torch.float32,
                         device=None) -> torch.Tensor:
    """The authors' RobotCar camera matrix scaled to ``height`` x ``width``.

    At 192x320 this is fx = fy = 245.761, cx = 160.91174, cy = 98.6758. Returns shape (B, 3, 3).
    """
    sy = height / ROBOTCAR_SIZE[0]
    sx = width / ROBOTCAR_SIZE[1]
    k = torch.tensor([[ROBOTCAR_FX * sx, 0.0, ROBOTCAR_CX * sx],
                      [0.0, ROBOTCAR_FX * sy, ROBOTCAR_CY * robotcar.KEEP_FRACTION * sy],
                      [0.0, 0.0, 1.0]], dtype=torch.float64)  # computed in float64, as numpy does
    return k.to(dtype=dtype, device=device).expand(batch, 3, 3).clone()  # [B, 3, 3]


def unit_baseline_pose(batch: int = 1, *, dtype=torch.float32, device=None) -> torch.Tensor:
    """Left-to-right stereo pose of the authors: identity with t_x = -1. Shape (B, 4, 4)."""
    pose = torch.eye(4, dtype=dtype, device=device)
    pose[0, 3] = -1.0
    return pose.expand(batch, 4, 4).clone()  # [B, 4, 4]


def as_b1hw(disp: torch.Tensor, name: str = "disparity") -> torch.Tensor:
    """(B, H, W) or (B, 1, H, W) -> (B, 1, H, W)."""
    if disp.dim() == 3:
        return disp.unsqueeze(1)  # [B, 1, H, W]
    if disp.dim() == 4 and disp.shape[1] == 1:
        return disp
    raise InputError(f"{name} must have shape (B, H, W) or (B, 1, H, W), got {tuple(disp.shape)}")


def ssim_loss(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel, per-channel ``clamp((1 - SSIM) / 2, 0, 1)`` of the authors.

    3x3 average pooling (stride 1) over a reflection-padded (1 px) copy, C1 = 0.01^2,
    C2 = 0.03^2. ``x`` and ``y`` of shape (B, C, H, W) in [0, 1]; returns shape (B, C, H, W).
    """
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")  # [B, C, H+2, W+2]
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")  # [B, C, H+2, W+2]
    mu_x = F.avg_pool2d(x, 3, 1)  # [B, C, H, W]
    mu_y = F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x**2, 3, 1) - mu_x**2
    sigma_y = F.avg_pool2d(y**2, 3, 1) - mu_y**2
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x**2 + mu_y**2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return torch.clamp((1 - num / den) / 2, 0, 1)


def photometric_map(target: torch.Tensor, warped: torch.Tensor) -> torch.Tensor:
    """``0.15 * mean_c |target - warped| + 0.85 * mean_c ssim_loss``.

    Both of shape (B, 3, H, W); returns shape (B, 1, H, W).
    """
    l1 = torch.abs(target - warped).mean(1, True)  # [B, 1, H, W]
    ssim = ssim_loss(target, warped).mean(1, True)  # [B, 1, H, W]
    return PHOTO_WEIGHTS[0] * l1 + PHOTO_WEIGHTS[1] * ssim


def photometric_loss(target: torch.Tensor, warped: torch.Tensor) -> torch.Tensor:
    """Scalar photometric loss, averaged as the authors do (over H, then W, then the batch).

    ``target`` (the left image) and ``warped`` (the right image warped to the left) of shape
    (B, 3, H, W) in [0, 1].
    """
    return photometric_map(target, warped).mean(2, True).mean(3, True).mean()


def warp_authors(right: torch.Tensor, disp: torch.Tensor, K: torch.Tensor,
                 pose: torch.Tensor) -> torch.Tensor:
    """Warp ``right`` to the left view exactly as the authors' ``ImageWarping`` does.

    depth = 100 / (disp + 1e-6); points = depth * K^-1 [x, y, 1]; projected with K after
    ``pose``; divided by z + 1e-7; normalised by (W - 1), (H - 1) to [-1, 1] and sampled with
    ``grid_sample(bilinear, padding 'border', align_corners=False)``. The (W - 1) normalisation
    belongs to align_corners=True, so samples land half a pixel off (the authors' quirk, kept).

    Args:
        right: image of shape (B, C, H, W).
        disp: disparity in the reference convention (see module docstring), of shape
            (B, 1, H, W) or (B, H, W).
        K: intrinsics at H x W, shape (B, 3, 3).
        pose: left-to-right pose, shape (B, 4, 4) (``unit_baseline_pose``).

    Returns:
        the warped image, shape (B, C, H, W).
    """
    disp = as_b1hw(disp)
    b, _, h, w = right.shape
    if disp.shape[0] != b or disp.shape[2:] != right.shape[2:]:
        raise InputError(f"disparity shape {tuple(disp.shape)} does not match image {tuple(right.shape)}")
    depth = DEPTH_SCALE / (disp + DISP_EPS)  # [B, 1, H, W]
    ys, xs = torch.meshgrid(torch.arange(h, dtype=right.dtype, device=right.device),
                            torch.arange(w, dtype=right.dtype, device=right.device), indexing="ij")
    ones = torch.ones(1, h * w, dtype=right.dtype, device=right.device)  # [1, H*W]
    pix = torch.cat([xs.reshape(1, -1), ys.reshape(1, -1), ones], 0).unsqueeze(0)  # [1, 3, H*W]
    cam = torch.matmul(torch.inverse(K), pix)  # [B, 3, H*W]
    cam = depth.reshape(b, 1, -1) * cam  # [B, 3, H*W]
    cam = torch.cat([cam, ones.expand(b, 1, h * w)], 1)  # [B, 4, H*W]
    cam = torch.matmul(pose, cam)  # [B, 4, H*W]
    cam = torch.matmul(K, cam[:, :3, :])  # [B, 3, H*W]
    uv = cam[:, :2, :] / (cam[:, 2, :].unsqueeze(1) + PROJECT_EPS)  # [B, 2, H*W]
    uv = uv.reshape(b, 2, h, w).permute(0, 2, 3, 1)  # [B, H, W, 2]
    scale = torch.tensor([w - 1, h - 1], dtype=uv.dtype, device=uv.device)
    grid = (uv / scale - 0.5) * 2  # [B, H, W, 2]
    return F.grid_sample(right, grid, mode="bilinear", padding_mode="border", align_corners=False)


def warp_pixels(right: torch.Tensor, disp_px: torch.Tensor, padding_mode: str = "border") -> torch.Tensor:
    """Exact horizontal warp: ``out[b, :, y, x] = right[b, :, y, x - d[b, y, x]]`` (bilinear).

    Args:
        right: image of shape (B, C, H, W).
        disp_px: disparity in pixels, positive, left-referenced, shape (B, 1, H, W) or (B, H, W).
        padding_mode: ``grid_sample`` padding outside the image ("border" as the authors).

    Returns:
        the right image resampled into the left view, shape (B, C, H, W).
    """
    disp_px = as_b1hw(disp_px)
    b, _, h, w = right.shape
    if disp_px.shape[0] != b or disp_px.shape[2:] != right.shape[2:]:
        raise InputError(f"disparity shape {tuple(disp_px.shape)} does not match image {tuple(right.shape)}")
    xs = torch.arange(w, dtype=right.dtype, device=right.device).reshape(1, 1, w)  # [1, 1, W]
    ys = torch.arange(h, dtype=right.dtype, device=right.device).reshape(1, h, 1)  # [1, H, 1]
    x_src = xs - disp_px[:, 0]  # [B, H, W] source column in pixels
    # align_corners=False: pixel i has its centre at normalised (2 i + 1) / size - 1
    gx = (2 * x_src + 1) / w - 1  # [B, H, W]
    gy = ((2 * ys + 1) / h - 1).expand_as(gx)  # [B, H, W]
    grid = torch.stack([gx, gy], -1)  # [B, H, W, 2]
    return F.grid_sample(right, grid, mode="bilinear", padding_mode=padding_mode, align_corners=False)


def distance_regulariser(p: torch.Tensor, gamma: float = 2.0, eps: float = DISTANCE_EPS) -> torch.Tensor:
    """``-mean((1 - p)^gamma * log(p + eps))`` over every element of ``p``.

    ``p`` holds nearest-neighbour distances (>= 0) of L2-normalised features, any shape, e.g.
    (B, N). Finite at p = 0 (there each element contributes -log(eps) = 13.8155 for eps = 1e-6,
    as the zero-padded fine positions do).
    """
    return (-((1 - p) ** gamma) * torch.log(p + eps)).mean()


def smoothness_loss(disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness of the authors (``get_disparity_smooth_loss``).

    ``mean(|d_x disp| * exp(-mean_c |d_x I|)) + mean(|d_y disp| * exp(-mean_c |d_y I|))``,
    not normalised by the mean disparity, so it scales with the disparity units.

    Args:
        disp: disparity of shape (B, 1, H, W) or (B, H, W).
        image: the left image of shape (B, 3, H, W) in [0, 1].
    """
    disp = as_b1hw(disp)
    grad_disp_x = torch.abs(disp[:, :, :, :-1] - disp[:, :, :, 1:])  # [B, 1, H, W-1]
    grad_disp_y = torch.abs(disp[:, :, :-1, :] - disp[:, :, 1:, :])  # [B, 1, H-1, W]
    grad_img_x = torch.mean(torch.abs(image[:, :, :, :-1] - image[:, :, :, 1:]), 1, keepdim=True)
    grad_img_y = torch.mean(torch.abs(image[:, :, :-1, :] - image[:, :, 1:, :]), 1, keepdim=True)
    return (grad_disp_x * torch.exp(-grad_img_x)).mean() + (grad_disp_y * torch.exp(-grad_img_y)).mean()


def check_units(units: str) -> None:
    """``UsageError`` unless ``units`` is one of :data:`UNITS`."""
    if units not in UNITS:
        raise UsageError(f"units must be one of {UNITS}, got {units!r}")


def compute_losses(preds: Sequence[torch.Tensor], left: torch.Tensor, right: torch.Tensor,
                   nn_distance_fine: torch.Tensor | None, *, units: str = "reference",
                   K: torch.Tensor | None = None, pose: torch.Tensor | None = None,
                   beta1: float = 1.0, beta2: float = 0.1,
                   smooth_weights: Sequence[float] = DEFAULT_SMOOTH_WEIGHTS) -> dict[str, torch.Tensor]:
    """The authors' DTD training terms for one batch.

    Args:
        preds: the model's predictions in training order (coarse matched, coarse propagated,
            fine refined, final), each of shape (B, 1, H, W) or (B, H, W) at full resolution, in
            ``units``.
        left: target image of shape (B, 3, H, W) in [0, 1].
        right: source image of shape (B, 3, H, W) in [0, 1].
        nn_distance_fine: fine left nearest-neighbour distances of shape (B, N), or None to drop
            the regulariser (then ``distance`` is 0).
        units: "reference" (authors' warp, K and unit-baseline pose) or "pixels" (exact warp by
            the disparity in pixels; ``K`` and ``pose`` must then be None).
        K: intrinsics (B, 3, 3) at H x W; default ``reference_intrinsics(H, W)``.
        pose: left-to-right pose (B, 4, 4); default ``unit_baseline_pose``.
        beta1: weight of the distance regulariser.
        beta2: weight of the smoothness sum.
        smooth_weights: per-prediction smoothness weights, one per prediction.

    Returns:
        dict of tensors: ``photo`` (N,) per prediction, ``smooth`` (N,) per prediction (before
        any weight), ``distance`` (), ``photo_sum`` (), ``smooth_sum`` () = sum(w_i * smooth_i),
        and ``total`` () = photo_sum + beta1 * distance + beta2 * smooth_sum.
    """
    check_units(units)
    if len(preds) != len(smooth_weights):
        raise InputError(f"got {len(preds)} predictions but {len(smooth_weights)} smoothness weights")
    if left.dim() != 4 or left.shape != right.shape:
        raise InputError(f"left {tuple(left.shape)} and right {tuple(right.shape)} must both be (B, 3, H, W)")
    b, _, h, w = left.shape
    if units == "reference":
        K = reference_intrinsics(h, w, b, dtype=left.dtype, device=left.device) if K is None else K
        pose = unit_baseline_pose(b, dtype=left.dtype, device=left.device) if pose is None else pose
    elif K is not None or pose is not None:
        raise UsageError("units='pixels' warps by the disparity directly; K and pose must be None")

    photo, smooth = [], []
    for disp in preds:
        disp = as_b1hw(disp, "prediction")  # [B, 1, H, W]
        if units == "reference":
            warped = warp_authors(right, disp, K, pose)  # [B, 3, H, W]
        else:
            warped = warp_pixels(right, disp)  # [B, 3, H, W]
        photo.append(photometric_loss(left, warped))
        smooth.append(smoothness_loss(disp, left))
    photo_t = torch.stack(photo)  # [N]
    smooth_t = torch.stack(smooth)  # [N]
    weights = torch.tensor(list(smooth_weights), dtype=smooth_t.dtype, device=smooth_t.device)  # [N]
    if nn_distance_fine is None:
        distance = torch.zeros((), dtype=left.dtype, device=left.device)
    else:
        distance = distance_regulariser(nn_distance_fine)
    photo_sum = photo_t.sum()
    smooth_sum = (weights * smooth_t).sum()
    total = photo_sum + beta1 * distance + beta2 * smooth_sum
    return {"photo": photo_t, "smooth": smooth_t, "distance": distance, "photo_sum": photo_sum,
            "smooth_sum": smooth_sum, "total": total}
