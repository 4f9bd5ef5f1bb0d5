"""Our additions to the DTD training loss: terms that are NOT in the authors' method.

The paper and the authors' ``train.py`` train with the terms of :mod:`export.losses` only
(photometric, edge-aware smoothness, the distance regulariser on the fine features). We added
the terms below to train our random-encoder stand-in model (models/README.md, stand-in). Each is
off by default, so :func:`training_losses` with the default :class:`LossWeights` is the authors'
loss, bit for bit.

Names. Each knob has one name, the :class:`LossWeights` field, which is also the destination of
its ``dtd-train`` flag (``--match-photo-weight`` -> ``match_photo_weight``; the one flag whose
words differ, ``--distance-coarse``, kept for its users, sets ``distance_coarse_weight``). A field
``<term>_weight`` weighs the loss-dict (and training-log) key ``<term>``, or ``<term>_sum`` for a
term with one value per prediction (as the authors' ``photo`` / ``photo_sum``). The authors' own
weights keep the paper's names ``beta1`` (of ``distance``) and ``beta2`` (of ``smooth_sum``).
Checkpoints and results written before these names hold ``beta_coarse``, ``beta_pyramid`` and
``beta_match`` (:data:`OLD_NAMES`); :meth:`LossWeights.from_dict` reads them.

- ``distance_coarse`` (``distance_coarse_weight`` > 0): the authors' distance regulariser again,
  on the coarse (1/8) left distances. The coarse mask multiplies the global matching's
  disparity, and where every coarse distance falls below zeta that branch gets no gradient at
  all. Training the random-encoder stand-in with the authors' loss alone did that (its coarse mask
  ended 0 on every pixel; the untrained head's is partly open; models/README.md).
- ``photo_pyramid`` (its factors ``photo_pyramid``, pixel units only): the photometric loss again
  on images area-downsampled by each factor ``s``, each prediction area-downsampled and divided by
  ``s`` (disparity in pixels of the smaller image); ``photo_pyramid_sum = sum_s sum_i
  photo_i^(s)`` is weighed by ``photo_pyramid_weight``. At full resolution the photometric
  gradient sees only a few pixels around the current estimate; at 1/s it sees ``s`` times as far,
  so a disparity far below the truth is still pulled up (the stand-in's large disparities,
  models/README.md).
- ``match_photo`` (``match_photo_weight`` > 0): a term on the 1/8 global matching's softmax
  ``prob`` over each row's candidate columns, scored by the L1 difference of the cells' 8 x 8
  image blocks (:func:`block_match_cost`): the expected cost ``sum_j prob_j * cost_j``
  (``match_temperature`` 0) or the cross-entropy to ``softmax(-cost / T)`` (``T`` > 0), meaned
  over cells. The photometric loss of the expected disparity only says "a little more" or "a
  little less"; this term scores every candidate in the row. The random-encoder stand-in's
  matching otherwise keeps its argmax on the zero-disparity candidate (models/README.md).
- ``supervised`` (``supervised_weight`` > 0, pixel units only): the mean over the predictions of
  the L1 error against a batch's ground-truth disparity on its valid pixels
  (:func:`supervised_disparity_loss`); 0 on a batch without ground truth (the unlabelled real
  pairs). This is not self-supervision at all: it is for the 192x320 stand-in, whose
  self-supervised loss fell while its held-back error rose (models/README.md), and it trains on the
  synthetic training pairs only (the held-back set is another seed).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

from dtd_runtime.errors import InputError, UsageError
from export.losses import (DEFAULT_SMOOTH_WEIGHTS, as_b1hw, check_units, compute_losses, distance_regulariser,
                           photometric_loss, warp_pixels)
from export.matching import right_of_query

#: names of :class:`LossWeights` fields in checkpoints and results written before them (TrainConfig
#: fields until issue 27); :meth:`LossWeights.from_dict` reads them as the field they map to
OLD_NAMES = {"beta_coarse": "distance_coarse_weight", "beta_pyramid": "photo_pyramid_weight",
             "beta_match": "match_photo_weight"}


def _finite_non_negative(value: Any) -> bool:
    return (isinstance(value, numbers.Real) and not isinstance(value, bool)
            and math.isfinite(value) and value >= 0)


def _as_tuple(name: str, value: Any) -> tuple:
    if isinstance(value, (str, bytes)):
        raise UsageError(f"{name} must be a sequence of numbers, got {value!r}")
    try:
        return tuple(value)
    except TypeError:
        raise UsageError(f"{name} must be a sequence of numbers, got {value!r}") from None


@dataclass(frozen=True)
class LossWeights:
    """Every weight of the training loss, validated here and nowhere else (``UsageError`` naming
    the field, the bad value and what was expected).

    The authors' weights (``beta1``, ``beta2``, ``smooth_weights``) and ours, whose defaults
    switch our terms off: ``LossWeights()`` is the authors' loss. Two of our fields shape a term
    rather than weigh it: ``photo_pyramid`` (its factors) and ``match_temperature`` (its form).
    Names: see the module docstring.
    """

    beta1: float = 1.0  # authors: weight of the fine distance regulariser, key distance
    beta2: float = 0.1  # authors: weight of the smoothness sum, key smooth_sum
    smooth_weights: tuple[float, ...] = DEFAULT_SMOOTH_WEIGHTS  # authors: per prediction, inside smooth_sum
    distance_coarse_weight: float = 0.0  # ours: weight of key distance_coarse (coarse 1/8 distances); 0: authors
    photo_pyramid: tuple[int, ...] = ()  # ours: factors of the downsampled photometric terms; (): authors
    photo_pyramid_weight: float = 1.0  # ours: weight of key photo_pyramid_sum (used only with factors)
    match_photo_weight: float = 0.0  # ours: weight of key match_photo (1/8 matching's block cost); 0: authors
    match_temperature: float = 0.0  # ours: 0: match_photo is the expected cost; > 0: cross-entropy to softmin(cost / T)
    supervised_weight: float = 0.0  # ours: weight of key supervised (L1 to ground truth, px); 0: authors

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.type != "float":
                continue
            value = getattr(self, f.name)
            if not _finite_non_negative(value):
                raise UsageError(f"{f.name} must be a finite number >= 0, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        smooth = _as_tuple("smooth_weights", self.smooth_weights)
        if len(smooth) != len(DEFAULT_SMOOTH_WEIGHTS) or not all(_finite_non_negative(w) for w in smooth):
            raise UsageError(f"smooth_weights must be {len(DEFAULT_SMOOTH_WEIGHTS)} finite numbers >= 0 (one per "
                             f"prediction), got {self.smooth_weights!r}")
        object.__setattr__(self, "smooth_weights", tuple(float(w) for w in smooth))
        factors = _as_tuple("photo_pyramid", self.photo_pyramid)
        if any(isinstance(s, bool) or not isinstance(s, numbers.Integral) or s < 2 for s in factors):
            raise UsageError(f"photo_pyramid factors must be integers >= 2, got {self.photo_pyramid!r}")
        if len(set(factors)) != len(factors):
            raise UsageError(f"photo_pyramid factors must differ, got {self.photo_pyramid!r}")
        object.__setattr__(self, "photo_pyramid", tuple(int(s) for s in factors))

    def check_units(self, units: str) -> None:
        """``UsageError`` unless ``units`` is one of :data:`export.losses.UNITS` and these terms can
        be trained in it (the pyramid needs "pixels")."""
        check_units(units)
        if self.photo_pyramid and units != "pixels":
            raise UsageError(f"photo_pyramid {self.photo_pyramid} needs units='pixels', got {units!r}")
        if self.supervised_weight > 0 and units != "pixels":
            raise UsageError(f"supervised_weight {self.supervised_weight} needs units='pixels' (ground truth "
                             f"is in pixels), got {units!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields (lists for the tuples); :meth:`from_dict` reads them back."""
        out = dataclasses.asdict(self)
        out["smooth_weights"] = list(self.smooth_weights)
        out["photo_pyramid"] = list(self.photo_pyramid)
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "LossWeights":
        """The weights of :meth:`to_dict`'s form; an old name (:data:`OLD_NAMES`) is read as its field.

        ``UsageError`` on a key that is neither, or on a field given under both names.
        """
        fields = {f.name for f in dataclasses.fields(cls)}
        kw: dict[str, Any] = {}
        for key, value in d.items():
            name = OLD_NAMES.get(key, key)
            if name not in fields:
                raise UsageError(f"unknown loss weight {key!r}, expected one of {sorted(fields)} "
                                 f"(or an old name of {sorted(OLD_NAMES)})")
            if name in kw:
                raise UsageError(f"loss weight {name!r} given twice (as {name!r} and its old name)")
            kw[name] = value
        return cls(**kw)

    @classmethod
    def split_record(cls, record: Mapping[str, Any]) -> tuple["LossWeights", dict[str, Any]]:
        """(the weights, the other entries) of a record that holds them among other settings.

        The weights are either one ``"loss"`` entry (:meth:`to_dict`'s form, as ``TrainConfig.to_dict``
        writes it) or, in checkpoints and results written before this class, flat entries under
        field or old names (``beta1``, ``beta_coarse``, ``photo_pyramid``, ...); none: the defaults.
        """
        names = {f.name for f in dataclasses.fields(cls)} | set(OLD_NAMES)
        flat = {k: v for k, v in record.items() if k in names}
        rest = {k: v for k, v in record.items() if k not in names and k != "loss"}
        if "loss" in record and flat:
            raise UsageError(f"loss weights given both as 'loss' and as {sorted(flat)}")
        nested = record.get("loss", {})
        if isinstance(nested, LossWeights):
            return nested, rest
        if not isinstance(nested, Mapping):
            raise UsageError(f"loss must be a mapping of loss weights, got {nested!r}")
        return cls.from_dict(flat or nested), rest


def pyramid_photometric_loss(left: torch.Tensor, right: torch.Tensor, disp_px: torch.Tensor,
                             factor: int) -> torch.Tensor:
    """Photometric loss at 1/``factor`` resolution, for a disparity in pixels of the full image.

    Not the authors' (our addition, ``dtd-train --photo-pyramid``).

    ``left``, ``right`` of shape (B, 3, H, W) in [0, 1] and ``disp_px`` of shape (B, 1, H, W) or
    (B, H, W) (pixels, positive, left-referenced) are area-downsampled by ``factor`` (``avg_pool2d``,
    H and W must be multiples of it); the disparity is then divided by ``factor`` (pixels of the
    small image) and :func:`photometric_loss` of the left against the exactly warped right is
    returned (a scalar). ``factor`` 1 is :func:`photometric_loss` of :func:`warp_pixels`.
    """
    disp_px = as_b1hw(disp_px)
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

    Not the authors' (our addition: the scores of the ``match_photo`` term).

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

    Not the authors' (our addition, ``dtd-train --match-photo-weight``): the photometric loss of the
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
    candidate up as hard as a near one. Not the authors' (our addition, ``dtd-train
    --match-photo-weight W --match-temperature T``).
    """
    if not (temperature > 0 and math.isfinite(temperature)):
        raise UsageError(f"match temperature must be a finite number > 0, got {temperature}")
    cost = _matching_block_cost(prob, left, right, factor)  # [B, h, w, w]
    excluded = right_of_query(cost.shape[-1], cost.device)  # [w, w]
    target = (-cost / temperature).masked_fill(excluded, -math.inf).softmax(-1)  # [B, h, w, w]
    log_p = prob.clamp_min(1e-12).log()  # [B, h, w, w]; excluded candidates have target 0
    return -(target.to(prob.dtype) * log_p).sum(-1).mean()


def supervised_disparity_loss(preds: Sequence[torch.Tensor], gt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean over the predictions of the mean |prediction - gt| over the valid pixels (a scalar, px).

    Not the authors' (our addition, ``dtd-train --supervised-weight``). ``preds``: each of shape
    (B, 1, H, W) or (B, H, W), disparity in pixels (positive, left-referenced); ``gt`` (B, 1, H, W)
    in the same units and ``valid`` (B, 1, H, W) bool. ``InputError`` when the shapes differ or
    no pixel is valid.
    """
    gt, valid = as_b1hw(gt, "ground truth"), as_b1hw(valid, "valid mask").bool()  # [B, 1, H, W]
    if gt.shape != valid.shape:
        raise InputError(f"ground truth {tuple(gt.shape)} and valid mask {tuple(valid.shape)} differ in shape")
    n = valid.sum()
    if int(n) == 0:
        raise InputError("no valid ground-truth pixel in the batch")
    errs = []
    for disp in preds:
        disp = as_b1hw(disp, "prediction")  # [B, 1, H, W]
        if disp.shape != gt.shape:
            raise InputError(f"prediction {tuple(disp.shape)} does not match ground truth {tuple(gt.shape)}")
        errs.append(((disp - gt).abs() * valid).sum() / n)
    return torch.stack(errs).mean()


def training_losses(preds: Sequence[torch.Tensor], left: torch.Tensor, right: torch.Tensor,
                    nn_distance_fine: torch.Tensor | None, *, units: str = "reference",
                    K: torch.Tensor | None = None, pose: torch.Tensor | None = None,
                    weights: LossWeights = LossWeights(), nn_distance_coarse: torch.Tensor | None = None,
                    match_prob: torch.Tensor | None = None, match_block: int = 8,
                    gt_disp: torch.Tensor | None = None, gt_valid: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """The loss ``dtd-train`` minimises: the authors' :func:`~export.losses.compute_losses` plus
    each of our terms that ``weights`` switches on (none by default: then it is the authors' loss).

    Args:
        preds, left, right, nn_distance_fine, units, K, pose: as :func:`~export.losses.compute_losses`.
        weights: every weight, the authors' and ours.
        nn_distance_coarse: coarse (1/8) left nearest-neighbour distances of shape (B, n); used
            only when ``weights.distance_coarse_weight`` > 0 (then required).
        match_prob: the 1/8 global matching's probabilities of shape (B, H/f, W/f, W/f)
            (``global_match_prob``); used only when ``weights.match_photo_weight`` > 0 (then required).
        match_block: f, the 1/8 matching's cell size in pixels of the input (2 x the patch stride:
            8 for ViT-S/8, 14 for DINOv2 ViT-S/14).
        gt_disp, gt_valid: the batch's ground-truth disparity in pixels and its valid mask, both
            (B, 1, H, W); used only when ``weights.supervised_weight`` > 0 (None: the term is 0).

    Returns:
        the dict of :func:`~export.losses.compute_losses`, its ``total`` plus
        ``distance_coarse_weight * distance_coarse`` () (a key present only when that weight is > 0),
        ``photo_pyramid_weight * photo_pyramid_sum`` () with ``photo_pyramid`` (N, S) per prediction
        and factor (keys present only when ``photo_pyramid`` is not empty), and
        ``match_photo_weight * match_photo`` () (a key present only when that weight is > 0) and
        ``supervised_weight * supervised`` () (present only when that weight is > 0; 0 for a batch
        without ground truth).
    """
    weights.check_units(units)
    if weights.distance_coarse_weight > 0 and nn_distance_coarse is None:
        raise UsageError("distance_coarse_weight > 0 needs nn_distance_coarse (the model's training output)")
    if weights.match_photo_weight > 0 and match_prob is None:
        raise UsageError("match_photo_weight > 0 needs match_prob (the model's training output global_match_prob)")
    out = compute_losses(preds, left, right, nn_distance_fine, units=units, K=K, pose=pose, beta1=weights.beta1,
                         beta2=weights.beta2, smooth_weights=weights.smooth_weights)
    if weights.distance_coarse_weight > 0:
        out["distance_coarse"] = distance_regulariser(nn_distance_coarse)
        out["total"] = out["total"] + weights.distance_coarse_weight * out["distance_coarse"]
    if weights.photo_pyramid:
        rows = [torch.stack([pyramid_photometric_loss(left, right, disp, s) for s in weights.photo_pyramid])
                for disp in preds]
        out["photo_pyramid"] = torch.stack(rows)  # [N, S]
        out["photo_pyramid_sum"] = out["photo_pyramid"].sum()
        out["total"] = out["total"] + weights.photo_pyramid_weight * out["photo_pyramid_sum"]
    if weights.match_photo_weight > 0:
        t = weights.match_temperature
        out["match_photo"] = (match_teacher_loss(match_prob, left, right, match_block, t) if t > 0
                              else match_photometric_loss(match_prob, left, right, match_block))
        out["total"] = out["total"] + weights.match_photo_weight * out["match_photo"]
    if weights.supervised_weight > 0:
        out["supervised"] = (supervised_disparity_loss(preds, gt_disp, gt_valid) if gt_disp is not None
                             else out["total"].new_zeros(()))
        out["total"] = out["total"] + weights.supervised_weight * out["supervised"]
    return out
