"""Self-supervised training losses of Dusk Till Dawn, as the authors' ``train.py`` computes them.

Terms (all on [0, 1] RGB images, never ImageNet-normalised ones):

- photometric: the right image warped to the left by each predicted disparity, per pixel
  ``0.15 * mean_c |L - W| + 0.85 * mean_c clamp((1 - SSIM) / 2, 0, 1)``, then the mean;
- distance regulariser on the fine left nearest-neighbour distances ``p``:
  ``-mean((1 - p)^gamma * log(p + 1e-6))``;
- edge-aware smoothness of each disparity against the left image;
- ``total = sum(photo) + beta1 * distance + beta2 * sum(w_i * smooth_i)``;
- optionally (not the authors'; ``beta_coarse`` > 0) the same regulariser on the coarse (1/8)
  left distances, ``+ beta_coarse * distance_coarse``: the coarse mask multiplies the global
  matching's disparity, and where every coarse distance falls below zeta that branch gets no
  gradient at all. Training the random-encoder stand-in with the authors' loss alone did that
  (its coarse mask ended 0 on every pixel; the untrained head's is partly open; models/README.md).
- optionally (not the authors'; ``pyramid`` factors, pixel units only) the photometric loss again on
  images area-downsampled by each factor ``s``, each prediction area-downsampled and divided by ``s``
  (disparity in pixels of the smaller image): ``+ beta_pyramid * sum_s sum_i photo_i^(s)``. At full
  resolution the photometric gradient sees only a few pixels around the current estimate; at 1/s it
  sees ``s`` times as far, so a disparity far below the truth is still pulled up (the stand-in's large
  disparities, models/README.md).
- optionally (not the authors'; ``beta_match`` > 0) a term on the 1/8 global matching's softmax
  ``prob`` over each row's candidate columns, scored by the L1 difference of the cells' 8 x 8
  image blocks (:func:`block_match_cost`): the expected cost ``sum_j prob_j * cost_j``
  (``match_temperature`` 0) or the cross-entropy to ``softmax(-cost / T)`` (``T`` > 0), meaned
  over cells, ``+ beta_match * match_photo``. The photometric loss of the expected disparity only
  says "a little more" or "a little less"; this term scores every candidate in the row. The
  random-encoder stand-in's matching otherwise keeps its argmax on the zero-disparity candidate
  (models/README.md).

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

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from dtd_runtime.evaluation import robotcar
from dtd_runtime.errors import InputError, UsageError
from export.matching import right_of_query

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


def _as_b1hw(disp: torch.Tensor, name: str = "disparity") -> torch.Tensor:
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


def pyramid_photometric_loss(left: torch.Tensor, right: torch.Tensor, disp_px: torch.Tensor,
                             factor: int) -> torch.Tensor:
    """Photometric loss at 1/``factor`` resolution, for a disparity in pixels of the full image.

    ``left``, ``right`` of shape (B, 3, H, W) in [0, 1] and ``disp_px`` of shape (B, 1, H, W) or
    (B, H, W) (pixels, positive, left-referenced) are area-downsampled by ``factor`` (``avg_pool2d``,
    H and W must be multiples of it); the disparity is then divided by ``factor`` (pixels of the
    small image) and :func:`photometric_loss` of the left against the exactly warped right is
    returned (a scalar). ``factor`` 1 is :func:`photometric_loss` of :func:`warp_pixels`.
    """
    disp_px = _as_b1hw(disp_px)
    h, w = left.shape[-2:]
    if not (isinstance(factor, int) and factor >= 1):
        raise UsageError(f"pyramid factor must be an integer >= 1, got {factor!r}")
    if h % factor or w % factor:
        raise InputError(f"image {h}x{w} is not a multiple of the pyramid factor {factor}")
    if factor == 1:
        return photometric_loss(left, warp_pixels(right, disp_px))
    small_l = F.avg_pool2d(left, factor)  # [B, 3, H/s, W/s]
    small_r = F.avg_pool2d(right, factor)  # [B, 3, H/s, W/s]
    small_d = F.avg_pool2d(disp_px, factor) / factor  # [B, 1, H/s, W/s] pixels of the small image
    return photometric_loss(small_l, warp_pixels(small_r, small_d))


def block_match_cost(left: torch.Tensor, right: torch.Tensor, factor: int = 8) -> torch.Tensor:
    """L1 cost of every left block against every right block of its row.

    ``left``, ``right`` of shape (B, 3, H, W) (H, W multiples of ``factor``) -> cost of shape
    (B, H/f, W/f, W/f): ``cost[b, y, i, j]`` is the mean absolute difference over the 3 x f x f
    values of the left block of pixels [f*y, f*y + f) x [f*i, f*i + f) and the right block at
    column j of the same block row. These blocks are the cells of the 1/8 global matching
    (f = 8); candidate j of cell i stands for the disparity f * (i - j) px. No gradient flows to
    the images.
    """
    if left.dim() != 4 or left.shape != right.shape:
        raise InputError(f"left {tuple(left.shape)} and right {tuple(right.shape)} must both be (B, 3, H, W)")
    b, _, h, w = left.shape
    if h % factor or w % factor:
        raise InputError(f"image {h}x{w} is not a multiple of the block size {factor}")
    hb, wb = h // factor, w // factor
    with torch.no_grad():
        lb = F.unfold(left, factor, stride=factor)  # [B, 3*f*f, hb*wb], blocks row-major
        rb = F.unfold(right, factor, stride=factor)  # [B, 3*f*f, hb*wb]
        k = lb.shape[1]
        lb = lb.view(b, k, hb, wb).permute(0, 2, 3, 1).reshape(b * hb, wb, k)  # [B*hb, wb, K]
        rb = rb.view(b, k, hb, wb).permute(0, 2, 3, 1).reshape(b * hb, wb, k)  # [B*hb, wb, K]
        cost = torch.cdist(lb, rb, p=1) / k  # [B*hb, wb, wb]: left block i against right block j
    return cost.view(b, hb, wb, wb)  # [B, hb, wb, wb]


def match_photometric_loss(prob: torch.Tensor, left: torch.Tensor, right: torch.Tensor,
                           factor: int = 8) -> torch.Tensor:
    """Expected block cost under the global matching's distribution (a scalar).

    ``prob`` of shape (B, H/f, W/f, W/f) (the 1/8 global matching's softmax over the candidates
    of each row, ``global_match_prob``, whose cells are f = 2 x patch stride pixels wide;
    excluded candidates carry probability 0), ``left``,
    ``right`` of shape (B, 3, H, W) in [0, 1]. Returns the mean over cells of
    ``sum_j prob[..., j] * cost[..., j]`` with ``cost`` of :func:`block_match_cost`.

    Not the authors' loss (``dtd-train --match-photo-weight``): the photometric loss of the
    expected disparity only says whether a cell's disparity should grow or shrink a little; this
    term scores every candidate column, so it moves probability to the best-matching block
    anywhere in the row, however far from the current estimate.
    """
    cost = _matching_block_cost(prob, left, right, factor)  # [B, h, w, w]
    return (prob * cost.to(prob.dtype)).sum(-1).mean()


def _matching_block_cost(prob: torch.Tensor, left: torch.Tensor, right: torch.Tensor, factor: int) -> torch.Tensor:
    """:func:`block_match_cost` of the images, checked against the matching ``prob`` it scores."""
    if prob.dim() != 4 or left.dim() != 4:
        raise InputError(f"prob {tuple(prob.shape)} must be (B, h, w, w) and left {tuple(left.shape)} (B, 3, H, W)")
    cost = block_match_cost(left, right, factor)  # [B, h, w, w]
    if prob.shape != cost.shape:
        raise InputError(f"matching probabilities {tuple(prob.shape)} do not fit images {tuple(left.shape)} "
                         f"at block size {factor}: expected {tuple(cost.shape)}")
    return cost


def match_teacher_loss(prob: torch.Tensor, left: torch.Tensor, right: torch.Tensor, factor: int = 8,
                       temperature: float = 0.01) -> torch.Tensor:
    """Cross-entropy of the global matching against the block costs' softmin (a scalar).

    Shapes as :func:`match_photometric_loss`. The target of cell i is ``softmax(-cost[..., j] /
    temperature)`` over its candidates j <= i (the classical block matcher's belief, from the
    images alone); returns the mean over cells of ``-sum_j target_j * log prob_j``. Its gradient on
    the matching's logits is ``prob - target``: unlike the expected cost, whose gradient on a
    candidate is scaled by that candidate's (small) probability, it pulls a far, improbable
    candidate up as hard as a near one. Not the authors' loss.
    """
    if not (temperature > 0 and math.isfinite(temperature)):
        raise UsageError(f"match temperature must be a finite number > 0, got {temperature}")
    cost = _matching_block_cost(prob, left, right, factor)  # [B, h, w, w]
    excluded = right_of_query(cost.shape[-1], cost.device)  # [w, w]
    target = (-cost / temperature).masked_fill(excluded, -math.inf).softmax(-1)  # [B, h, w, w]
    log_p = prob.clamp_min(1e-12).log()  # [B, h, w, w]; excluded candidates have target 0
    return -(target.to(prob.dtype) * log_p).sum(-1).mean()


def check_pyramid(pyramid: Sequence[int], beta_pyramid: float, units: str) -> tuple[int, ...]:
    """Validated pyramid factors (a tuple of ints >= 2) for ``units``; raises ``UsageError``."""
    factors = tuple(pyramid)
    for s in factors:
        if isinstance(s, bool) or not isinstance(s, int) or s < 2:
            raise UsageError(f"pyramid factors must be integers >= 2, got {factors}")
    if len(set(factors)) != len(factors):
        raise UsageError(f"pyramid factors must differ, got {factors}")
    if not (beta_pyramid >= 0 and math.isfinite(beta_pyramid)):
        raise UsageError(f"beta_pyramid must be a finite number >= 0, got {beta_pyramid}")
    if factors and units != "pixels":
        raise UsageError(f"the pyramid photometric term needs units='pixels', got {units!r}")
    return factors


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
    disp = _as_b1hw(disp)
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
    disp_px = _as_b1hw(disp_px)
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
    disp = _as_b1hw(disp)
    grad_disp_x = torch.abs(disp[:, :, :, :-1] - disp[:, :, :, 1:])  # [B, 1, H, W-1]
    grad_disp_y = torch.abs(disp[:, :, :-1, :] - disp[:, :, 1:, :])  # [B, 1, H-1, W]
    grad_img_x = torch.mean(torch.abs(image[:, :, :, :-1] - image[:, :, :, 1:]), 1, keepdim=True)
    grad_img_y = torch.mean(torch.abs(image[:, :, :-1, :] - image[:, :, 1:, :]), 1, keepdim=True)
    return (grad_disp_x * torch.exp(-grad_img_x)).mean() + (grad_disp_y * torch.exp(-grad_img_y)).mean()


def _check_units(units: str) -> None:
    if units not in UNITS:
        raise UsageError(f"units must be one of {UNITS}, got {units!r}")


def compute_losses(preds: Sequence[torch.Tensor], left: torch.Tensor, right: torch.Tensor,
                   nn_distance_fine: torch.Tensor | None, *, units: str = "reference",
                   K: torch.Tensor | None = None, pose: torch.Tensor | None = None,
                   beta1: float = 1.0, beta2: float = 0.1,
                   smooth_weights: Sequence[float] = DEFAULT_SMOOTH_WEIGHTS,
                   nn_distance_coarse: torch.Tensor | None = None,
                   beta_coarse: float = 0.0, pyramid: Sequence[int] = (),
                   beta_pyramid: float = 1.0, match_prob: torch.Tensor | None = None,
                   beta_match: float = 0.0, match_block: int = 8,
                   match_temperature: float = 0.0) -> dict[str, torch.Tensor]:
    """All DTD training terms for one batch.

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
        nn_distance_coarse: coarse (1/8) left nearest-neighbour distances of shape (B, n); used
            only when ``beta_coarse`` > 0 (then required).
        beta_coarse: weight of the regulariser on the coarse distances; 0 (default) is the
            authors' loss, which regularises only the fine distances.
        pyramid: downsampling factors (integers >= 2, pixel units only) of the extra photometric
            terms (:func:`pyramid_photometric_loss`, every prediction at every factor); empty
            (default) is the authors' loss.
        beta_pyramid: weight of their sum.
        match_prob: the 1/8 global matching's probabilities of shape (B, H/8, W/8, W/8)
            (``global_match_prob``); used only when ``beta_match`` > 0 (then required).
        beta_match: weight of the block-cost term on ``match_prob``; 0 (default) is the authors' loss.
        match_block: the 1/8 matching's cell size in pixels of the input (2 x the patch stride:
            8 for ViT-S/8, 14 for DINOv2 ViT-S/14).
        match_temperature: 0 (default): the term is :func:`match_photometric_loss` (expected
            cost); > 0: :func:`match_teacher_loss` at this temperature.

    Returns:
        dict of tensors: ``photo`` (N,) per prediction, ``smooth`` (N,) per prediction (before
        any weight), ``distance`` (), ``photo_sum`` (), ``smooth_sum`` () = sum(w_i * smooth_i),
        and ``total`` () = photo_sum + beta1 * distance + beta2 * smooth_sum
        (+ beta_coarse * ``distance_coarse`` (), a key present only when beta_coarse > 0;
        + beta_pyramid * ``photo_pyramid_sum`` () with ``photo_pyramid`` (N, S) per prediction and
        factor, keys present only when ``pyramid`` is not empty;
        + beta_match * ``match_photo`` (), a key present only when beta_match > 0).
    """
    _check_units(units)
    factors = check_pyramid(pyramid, beta_pyramid, units)
    if not (beta_coarse >= 0 and math.isfinite(beta_coarse)):
        raise UsageError(f"beta_coarse must be a finite number >= 0, got {beta_coarse}")
    if beta_coarse > 0 and nn_distance_coarse is None:
        raise UsageError("beta_coarse > 0 needs nn_distance_coarse (the model's training output)")
    check_beta_match(beta_match)
    if beta_match > 0 and match_prob is None:
        raise UsageError("beta_match > 0 needs match_prob (the model's training output global_match_prob)")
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
        disp = _as_b1hw(disp, "prediction")  # [B, 1, H, W]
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
    out = {"photo": photo_t, "smooth": smooth_t, "distance": distance, "photo_sum": photo_sum,
           "smooth_sum": smooth_sum, "total": total}
    if beta_coarse > 0:
        out["distance_coarse"] = distance_regulariser(nn_distance_coarse)
        out["total"] = out["total"] + beta_coarse * out["distance_coarse"]
    if factors:
        rows = [torch.stack([pyramid_photometric_loss(left, right, disp, s) for s in factors]) for disp in preds]
        out["photo_pyramid"] = torch.stack(rows)  # [N, S]
        out["photo_pyramid_sum"] = out["photo_pyramid"].sum()
        out["total"] = out["total"] + beta_pyramid * out["photo_pyramid_sum"]
    if beta_match > 0:
        out["match_photo"] = (match_teacher_loss(match_prob, left, right, match_block, match_temperature)
                              if match_temperature > 0 else match_photometric_loss(match_prob, left, right, match_block))
        out["total"] = out["total"] + beta_match * out["match_photo"]
    return out


def check_beta_match(beta_match: float) -> float:
    """``beta_match`` if it is a finite number >= 0; raises ``UsageError``."""
    if isinstance(beta_match, bool) or not (beta_match >= 0 and math.isfinite(beta_match)):
        raise UsageError(f"beta_match must be a finite number >= 0, got {beta_match}")
    return float(beta_match)


class DTDLoss(torch.nn.Module):
    """Module form of :func:`compute_losses` with its weights and units fixed at construction.

    ``forward(preds, left, right, nn_distance_fine, K=None, pose=None, nn_distance_coarse=None)``
    takes the shapes of :func:`compute_losses` and returns its dict; ``nn_distance_coarse`` is
    needed when ``beta_coarse`` > 0 (the coarse distance regulariser, 0 = the authors' loss).
    ``pyramid`` / ``beta_pyramid``: the extra downsampled photometric terms (empty = the authors').
    """

    def __init__(self, units: str = "reference", beta1: float = 1.0, beta2: float = 0.1,
                 smooth_weights: Sequence[float] = DEFAULT_SMOOTH_WEIGHTS, beta_coarse: float = 0.0,
                 pyramid: Sequence[int] = (), beta_pyramid: float = 1.0) -> None:
        super().__init__()
        _check_units(units)
        self.pyramid = check_pyramid(pyramid, beta_pyramid, units)
        self.beta_pyramid = float(beta_pyramid)
        if not (beta_coarse >= 0 and math.isfinite(beta_coarse)):
            raise UsageError(f"beta_coarse must be a finite number >= 0, got {beta_coarse}")
        self.units = units
        self.beta1 = float(beta1)
        self.beta2 = float(beta2)
        self.smooth_weights = tuple(float(x) for x in smooth_weights)
        self.beta_coarse = float(beta_coarse)

    def forward(self, preds: Sequence[torch.Tensor], left: torch.Tensor, right: torch.Tensor,
                nn_distance_fine: torch.Tensor | None, K: torch.Tensor | None = None,
                pose: torch.Tensor | None = None,
                nn_distance_coarse: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        return compute_losses(preds, left, right, nn_distance_fine, units=self.units, K=K, pose=pose,
                              beta1=self.beta1, beta2=self.beta2, smooth_weights=self.smooth_weights,
                              nn_distance_coarse=nn_distance_coarse, beta_coarse=self.beta_coarse,
                              pyramid=self.pyramid, beta_pyramid=self.beta_pyramid)

    def extra_repr(self) -> str:
        return (f"units={self.units!r}, beta1={self.beta1}, beta2={self.beta2}, smooth_weights={self.smooth_weights}, "
                f"beta_coarse={self.beta_coarse}, pyramid={self.pyramid}, beta_pyramid={self.beta_pyramid}")
