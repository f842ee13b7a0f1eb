"""Losses of the 2D model: Panoptic-DeepLab terms, Hu et al.'s depth terms, multi-plane BCE.

Weights and normalisations follow the official configs (``configs/front.yaml``): every term is
returned already weighted, under its own name, so a LightningModule only sums and logs them.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

LOG2 = math.log(2.0)
# The terms computed from the predicted depth.
DEPTH_TERMS = frozenset({"depth", "gradient", "normal", "depth_scale", "depth_si"})
# Sobel kernel along x (columns); its transpose differentiates along y (rows).
_SOBEL_X = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]])


def _weighted_mean(values: Tensor, weight: Tensor, total: Tensor | None = None) -> Tensor:
    """sum(values * weight) / total (default: sum(weight)); 0 with a live graph when empty."""
    total = weight.sum() if total is None else total
    # Weights are non-negative, so an all-zero weight also zeroes the numerator.
    return (values * weight).sum() / total.clamp_min(1e-12)


def _depth_error(pred: Tensor, target: Tensor, robust: bool = True) -> Tensor:
    """Hu et al.'s robust error log(|pred - target| + 0.5), shifted by log 2 to be 0 at equality;
    with ``robust=False`` the plain |pred - target| (its gradient does not fade for large errors).
    """
    error = (pred - target).abs()
    return torch.log(error + 0.5) + LOG2 if robust else error


def _frame_log_moments(pred: Tensor, gt: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """(B,) means of log(pred / gt) and of its square over each frame's valid pixels (0 for a
    frame without); pred, gt, valid (B, 1, h, w).

    Predictions below 1 cm are clamped (the head is unconstrained; log needs > 0).
    """
    log_ratio = torch.log(pred.clamp_min(0.01)) - torch.log(gt.clamp_min(0.01))
    count = valid.flatten(1).sum(1).clamp_min(1.0)
    mean = (log_ratio * valid).flatten(1).sum(1) / count
    return mean, (log_ratio.square() * valid).flatten(1).sum(1) / count


def depth_gradients(depth: Tensor) -> tuple[Tensor, Tensor]:
    """Sobel derivatives of a depth map, replicate-padded so the border is not a fake edge.

    Args:
        depth: (B, 1, h, w) float, metres.

    Returns:
        (dx, dy): (B, 1, h, w) each, metres per pixel (x 8, the Sobel gain).
    """
    kernel = torch.stack([_SOBEL_X, _SOBEL_X.T]).unsqueeze(1).to(depth)  # (2, 1, 3, 3)
    grad = F.conv2d(F.pad(depth, (1, 1, 1, 1), mode="replicate"), kernel)
    return grad[:, :1], grad[:, 1:]


def _check(batch: dict[str, Tensor], key: str, shape: tuple[int, ...], where: str) -> Tensor:
    """``batch[key]`` after checking its shape (-1 = any size); errors name the key."""
    if key not in batch:
        raise KeyError(f"Loss2D: {where} has no key {key!r} (keys: {sorted(batch)})")
    value = batch[key]
    if value.dim() != len(shape) or any(e not in (-1, a) for e, a in zip(shape, value.shape)):
        expected = tuple("*" if e == -1 else e for e in shape)
        raise ValueError(
            f"Loss2D: {where}[{key!r}] has shape {tuple(value.shape)}, expected {expected}"
        )
    return value


class Loss2D(nn.Module):
    """Weighted 2D losses of BUOL (official config weights as defaults).

    Terms, with (B, h, w) targets from ``buol.data`` (docs/design.md):

    - ``loss_semantic2d``: cross-entropy, per-pixel ``semantic_weight2d``, normalised by the sum
      of weights; pixels labelled ``ignore_index`` are skipped. With ``semantic_top_k < 1``:
      Panoptic-DeepLab's hard-pixel mining instead, the mean of the largest weighted per-pixel
      losses, that fraction of the batch's pixels (a departure from BUOL's code).
    - ``loss_center2d``: squared error on ``center_weight2d`` pixels, normalised by their weight.
    - ``loss_offset2d``: L1 of (dy, dx), summed over both, on ``offset_weight2d`` pixels.
    - ``loss_depth``: mean of log(|d - d*| + 0.5) + log 2 on valid pixels (d* > 0); with
      ``depth_robust=False`` the mean of |d - d*| (metres; not in BUOL).
    - ``loss_gradient``: the same on the Sobel dx plus on dy, where the 3x3 window is valid.
    - ``loss_normal``: mean of |1 - cos(n, n*)|, n = (-dx, -dy, 1), on the same pixels.
    - ``loss_depth_scale``: the squared mean of log(d / d*) over each frame's valid pixels,
      averaged over frames: one wrong scale per frame (not in BUOL; off by default).
    - ``loss_depth_si``: Eigen et al.'s scale-invariant error, per frame the variance of
      log(d / d*) over its valid pixels, averaged over frames: the shape with the per-frame
      scale left free (not in BUOL; off by default).
    - ``loss_occupancy2d``: BCE with logits summed over ``occupancy2d_weight``, divided by the
      number of valid-depth pixels.

    A term with weight 0 is not computed and not returned.

    Args:
        semantic, center, offset, depth, gradient, normal, depth_scale, depth_si, occupancy: term
            weights.
        ignore_index: semantic label without loss.
        semantic_top_k: fraction of pixels kept by hard-pixel mining; 1 = off (official).
        depth_robust: Hu et al.'s log error in the depth and gradient terms (official); False
            = plain L1.
    """

    def __init__(
        self,
        *,
        semantic: float = 1.0,
        center: float = 200.0,
        offset: float = 0.01,
        depth: float = 10.0,
        gradient: float = 10.0,
        normal: float = 10.0,
        depth_scale: float = 0.0,
        depth_si: float = 0.0,
        occupancy: float = 0.1,
        ignore_index: int = 255,
        semantic_top_k: float = 1.0,
        depth_robust: bool = True,
    ) -> None:
        super().__init__()
        if not 0 < semantic_top_k <= 1:
            raise ValueError(f"Loss2D semantic_top_k must be in (0, 1], got {semantic_top_k}")
        self.semantic_top_k, self.depth_robust = semantic_top_k, depth_robust
        self.weights = {
            "semantic2d": semantic,
            "center2d": center,
            "offset2d": offset,
            "depth": depth,
            "gradient": gradient,
            "normal": normal,
            "depth_scale": depth_scale,
            "depth_si": depth_si,
            "occupancy2d": occupancy,
        }
        if any(w < 0 for w in self.weights.values()):
            raise ValueError(f"Loss2D weights must be >= 0, got {self.weights}")
        self.ignore_index = ignore_index

    def forward(self, outputs: dict[str, Tensor], batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """Compute the weighted loss terms.

        Args:
            outputs: ``Model2D`` outputs: ``semantic2d`` (B, C, h, w), ``center2d`` (B, 1, h, w),
                ``offset2d`` (B, 2, h, w), ``depth`` (B, 1, h, w), ``occupancy2d`` (B, M, h, w).
            batch: targets: ``semantic2d`` (B, h, w) int64, ``semantic_weight2d``,
                ``center_weight2d``, ``offset_weight2d``, ``depth`` (B, h, w) float32,
                ``center2d`` (B, 1, h, w), ``offset2d`` (B, 2, h, w), ``occupancy2d`` and
                ``occupancy2d_weight`` (B, M, h, w).

        Returns:
            ``loss_<term>`` -> scalar, already multiplied by its weight.

        Raises:
            KeyError: a needed key is missing. ValueError: a shape does not match.
        """
        terms = [name for name, w in self.weights.items() if w > 0]
        b, h, w = self._size(outputs)
        losses: dict[str, Tensor] = {}
        if "semantic2d" in terms:
            losses["semantic2d"] = self._semantic(outputs, batch, b, h, w)
        if "center2d" in terms:
            pred = _check(outputs, "center2d", (b, 1, h, w), "outputs")
            target = _check(batch, "center2d", (b, 1, h, w), "batch")
            weight = _check(batch, "center_weight2d", (b, h, w), "batch").unsqueeze(1)
            losses["center2d"] = _weighted_mean((pred - target).square(), weight)
        if "offset2d" in terms:
            pred = _check(outputs, "offset2d", (b, 2, h, w), "outputs")
            target = _check(batch, "offset2d", (b, 2, h, w), "batch")
            weight = _check(batch, "offset_weight2d", (b, h, w), "batch").unsqueeze(1)
            # Summed over (dy, dx), divided by the number of weighted pixels (Panoptic-DeepLab).
            losses["offset2d"] = _weighted_mean((pred - target).abs(), weight, weight.sum())
        if (DEPTH_TERMS | {"occupancy2d"}) & set(terms):
            losses.update(self._depth_terms(outputs, batch, terms, b, h, w))
        return {f"loss_{k}": v * self.weights[k] for k, v in losses.items()}

    @staticmethod
    def _size(outputs: dict[str, Tensor]) -> tuple[int, int, int]:
        for key in ("semantic2d", "center2d", "offset2d", "depth", "occupancy2d"):
            if key in outputs:
                b, _, h, w = _check(outputs, key, (-1, -1, -1, -1), "outputs").shape
                return b, h, w
        raise KeyError(f"Loss2D: outputs hold no 2D model key (keys: {sorted(outputs)})")

    def _semantic(self, outputs: dict, batch: dict, b: int, h: int, w: int) -> Tensor:
        logits = _check(outputs, "semantic2d", (b, -1, h, w), "outputs")
        target = _check(batch, "semantic2d", (b, h, w), "batch")
        weight = _check(batch, "semantic_weight2d", (b, h, w), "batch")
        ce = F.cross_entropy(logits, target, ignore_index=self.ignore_index, reduction="none")
        weight = weight * (target != self.ignore_index)
        if self.semantic_top_k == 1:
            return _weighted_mean(ce, weight)
        # Ignored pixels weigh 0, so they are picked only when fewer pixels than k have loss.
        k = max(1, int(self.semantic_top_k * ce.numel()))
        return (ce * weight).flatten().topk(k, sorted=False).values.mean()

    def _depth_terms(
        self, outputs: dict, batch: dict, terms: list[str], b: int, h: int, w: int
    ) -> dict[str, Tensor]:
        gt = _check(batch, "depth", (b, h, w), "batch").unsqueeze(1)
        valid = (gt > 0).to(gt.dtype)
        losses = {}
        if "occupancy2d" in terms:
            logits = _check(outputs, "occupancy2d", (b, -1, h, w), "outputs")
            m = logits.shape[1]
            target = _check(batch, "occupancy2d", (b, m, h, w), "batch")
            mask = _check(batch, "occupancy2d_weight", (b, m, h, w), "batch")
            bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
            losses["occupancy2d"] = _weighted_mean(bce, mask, valid.sum())
        if not DEPTH_TERMS & set(terms):
            return losses
        pred = _check(outputs, "depth", (b, 1, h, w), "outputs")
        if "depth" in terms:
            losses["depth"] = _weighted_mean(_depth_error(pred, gt, self.depth_robust), valid)
        if {"depth_scale", "depth_si"} & set(terms):
            mean, mean_square = _frame_log_moments(pred, gt, valid)
            if "depth_scale" in terms:
                losses["depth_scale"] = mean.square().mean()
            if "depth_si" in terms:  # the per-frame variance
                losses["depth_si"] = (mean_square - mean.square()).mean()
        if not {"gradient", "normal"} & set(terms):
            return losses
        # Derivatives are only trusted where the whole 3x3 Sobel window has valid depth.
        inner = -F.max_pool2d(-valid, 3, stride=1, padding=1)
        (dx, dy), (dx_gt, dy_gt) = depth_gradients(pred), depth_gradients(gt)
        if "gradient" in terms:
            robust = self.depth_robust
            err = _depth_error(dx, dx_gt, robust) + _depth_error(dy, dy_gt, robust)
            losses["gradient"] = _weighted_mean(err, inner)
        if "normal" in terms:
            ones = torch.ones_like(dx)
            normal = torch.cat([-dx, -dy, ones], dim=1)
            normal_gt = torch.cat([-dx_gt, -dy_gt, ones], dim=1)
            cos = F.cosine_similarity(normal, normal_gt, dim=1).unsqueeze(1)
            losses["normal"] = _weighted_mean((1 - cos).abs(), inner)
        return losses
