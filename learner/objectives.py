"""Training losses and evaluation metrics of the DSLP field, exactly as docs/method.md §6.

Pure functions on batched tensors. Maps are (B, H, W); bins are (B, M, H, W); the model's heads
give logits, so every log-probability comes from log-sigmoid or log-softmax (docs/method.md §13).
"""

from __future__ import annotations

import logging
from typing import Literal, NamedTuple

import torch
from torch import Tensor
from torch.nn import functional

from agent.eval.field_metrics import DP_EPS, WINDOW_HALF_BINS

log = logging.getLogger(__name__)

AlphaMode = Literal["ib", "const", "mean", "bce"]
Scope = Literal["frame", "observed"]
SLP_WEIGHT = 300.0  # L = 300 L_SLP + L_DP, the reference constant (docs/method.md §6)
CONST_ALPHA = 0.1  # the "const" alpha ablation: the best of the paper's constants (docs/method.md §6)


class LossParts(NamedTuple):
    """The total training loss and its two terms (scalars, batch means)."""

    total: Tensor
    slp: Tensor
    dp: Tensor


def guarded_n_obs(n_pos: Tensor, n_obs: Tensor) -> Tensor:
    """N_obs <- max(N_obs, N_pos + 1): keeps alpha_IB <= 1 and the normaliser positive (docs/method.md §6)."""
    return torch.maximum(n_obs, n_pos + 1)


def alpha_ib(n_pos: Tensor, n_obs: Tensor) -> Tensor:
    """Per-sample alpha_IB = (N_pos + 1) / N_obs, with the N_obs guard; (B,) float."""
    return (n_pos + 1) / guarded_n_obs(n_pos, n_obs)


def slp_loss(
    logits: Tensor,
    label: Tensor,
    drivable: Tensor,
    *,
    alpha: AlphaMode = "ib",
    alpha_value: float = CONST_ALPHA,
    scope: Scope = "frame",
) -> Tensor:
    """L_SLP averaged over the batch (docs/method.md §6).

    Args:
        logits: (B, 1, H, W) or (B, H, W) SLP logits.
        label: (B, H, W) Y in {0, 1}.
        drivable: (B, H, W) bool D; N_obs = |D|, and Omega = D when `scope` is "observed".
        alpha: "ib" per-sample alpha_IB; "const" and "mean" use `alpha_value` (0.1, or the dataset
            mean of alpha_IB, paper 0.122); "bce" weighs both terms 1.
    """
    logits = logits.reshape(label.shape)
    y = label.to(logits.dtype)
    n_pos = y.sum(dim=(1, 2))
    n_obs = guarded_n_obs(n_pos, drivable.sum(dim=(1, 2)).to(logits.dtype))
    omega = torch.ones_like(y) if scope == "frame" else drivable.to(logits.dtype)
    neg = -((1 - y) * omega * functional.logsigmoid(-logits)).sum(dim=(1, 2))  # -log(1 - y_hat) on Omega
    pos = -(y * functional.logsigmoid(logits)).sum(dim=(1, 2))  # -log y_hat on all cells
    if alpha == "bce":
        w_neg, w_pos = torch.ones_like(n_pos), torch.ones_like(n_pos)
    else:
        a = alpha_ib(n_pos, n_obs) if alpha == "ib" else torch.full_like(n_pos, alpha_value)
        w_neg, w_pos = a, 1 - a
    return ((w_neg * neg + w_pos * pos) / (n_obs + 1)).mean()


def dp_loss(logits: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """L_DP: per sample, KL(w || w_hat) summed over labelled cells / max(|L|, 1); batch mean (docs/method.md §6).

    Args:
        logits: (B, M, H, W) DP logits, or (K, M) those of the K labelled cells in `mask.nonzero()` order
            (the trainer applies the per-cell DP head there only, learner/train.py).
        target: (B, M, H, W) pmf w per cell; only the cells of L are read.
        mask: (B, H, W) bool L, the labelled cells.
    """
    # only the labelled cells, a few % of the frame: the softmax over all (B, M, H, W) cost as much as the forward
    b, i, j = mask.nonzero(as_tuple=True)
    at = logits if logits.ndim == 2 else logits.permute(0, 2, 3, 1)[b, i, j]
    log_w_hat = functional.log_softmax(at, dim=1)  # (K, M)
    w = target.permute(0, 2, 3, 1)[b, i, j].to(log_w_hat.dtype)
    # xlogy makes the w = 0 terms exactly 0
    kl = (torch.xlogy(w, w) - w * log_w_hat).sum(dim=1)  # (K,)
    per_sample = kl.new_zeros(len(mask)).index_add_(0, b, kl) / mask.sum(dim=(1, 2)).clamp(min=1)
    return per_sample.mean()


def total_loss(
    slp: Tensor,
    dp: Tensor,
    label: Tensor,
    drivable: Tensor,
    dp_target: Tensor,
    dp_mask: Tensor,
    *,
    slp_weight: float = SLP_WEIGHT,
    alpha: AlphaMode = "ib",
    alpha_value: float = CONST_ALPHA,
    scope: Scope = "frame",
) -> LossParts:
    """L = slp_weight * L_SLP + L_DP (the reference's 300:1, docs/method.md §6); `dp` as `dp_loss` takes it."""
    l_slp = slp_loss(slp, label, drivable, alpha=alpha, alpha_value=alpha_value, scope=scope)
    l_dp = dp_loss(dp, dp_target, dp_mask)
    return LossParts(slp_weight * l_slp + l_dp, l_slp, l_dp)


def nll_slp(logits: Tensor, gt: Tensor, drivable: Tensor) -> tuple[Tensor, Tensor]:
    """Per-sample (NLL_SLP over N_obs, NLL_SLP* over all N^2 cells), each (B,) (docs/method.md §6).

    Args:
        logits: (B, 1, H, W) or (B, H, W); gt: (B, H, W) GT-lane raster g; drivable: (B, H, W) bool D.
    """
    logits = logits.reshape(gt.shape)
    g = gt.to(logits.dtype)
    bce = functional.binary_cross_entropy_with_logits(logits, g, reduction="none").sum(dim=(1, 2))
    n_obs = guarded_n_obs(g.sum(dim=(1, 2)), drivable.sum(dim=(1, 2)).to(logits.dtype))
    return bce / n_obs, bce / gt[0].numel()


def nll_dp(logits: Tensor, gt_target: Tensor, gt_mask: Tensor) -> Tensor:
    """Per-sample NLL_DP = mean over GT-labelled cells of -sum_k w_k log(w_hat_k + 1e-12); NaN if none."""
    w_hat = functional.softmax(logits, dim=1)
    ce = -(gt_target * torch.log(w_hat + DP_EPS)).sum(dim=1)  # (B, H, W)
    m = gt_mask.to(ce.dtype)
    n = m.sum(dim=(1, 2))
    return torch.where(n > 0, (ce * m).sum(dim=(1, 2)) / n.clamp(min=1), torch.full_like(n, float("nan")))


def mode_bins(target: Tensor, mask: Tensor, min_mass: float = 1e-3) -> Tensor:
    """GT modes as bins b(theta_g): circular local maxima of the pmf, (B, M, H, W) bool.

    A mode exactly on a bin edge splits equally between two bins; `>=` on the left and `>` on the
    right picks the upper one, which is b(theta) = floor(theta / Delta) (docs/method.md §4).
    """
    left, right = target.roll(1, dims=1), target.roll(-1, dims=1)
    peak = (target >= left) & (target > right) & (target > min_mass)
    return peak & mask.unsqueeze(1)


def directional_accuracy(logits: Tensor, gt_modes: Tensor, gt_mask: Tensor) -> tuple[Tensor, Tensor]:
    """Per-sample (correct cells, GT-labelled cells), each (B,) int64 (docs/method.md §6, ours).

    A labelled cell is correct iff for each of its GT mode bins b, the predicted mass on
    b-4..b+4 (mod M) exceeds 9/M.
    """
    w_hat = functional.softmax(logits, dim=1)
    bins = w_hat.shape[1]
    offsets = range(-WINDOW_HALF_BINS, WINDOW_HALF_BINS + 1)
    window = sum(w_hat.roll(o, dims=1) for o in offsets)  # window[k] = sum of w_hat[k-4 .. k+4]
    ok = (window > len(offsets) / bins) | ~gt_modes
    labelled = gt_mask & gt_modes.any(dim=1)
    correct = ok.all(dim=1) & labelled
    return correct.sum(dim=(1, 2)), labelled.sum(dim=(1, 2))
