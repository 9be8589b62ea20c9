"""Losses shared by the depth models."""

from __future__ import annotations

import torch

RANGE_EDGES_M = (10.0, 100.0, 250.0, 500.0)
"""edges of the depth bands 0-10, 10-100, 100-250, 250-500 and 500-1000 m: the evaluation's bands
(learn.metrics.RANGES_M; a test holds them equal)"""


def range_balance_weights(target: torch.Tensor, valid: torch.Tensor, power: float) -> torch.Tensor:
    """Per-pixel loss weights that level the depth bands of a batch: a valid pixel whose band holds
    the share s of the batch's valid pixels weighs s^-power, scaled to mean 1 over the valid
    pixels (0 elsewhere). power 0: every pixel alike; 1: every band present weighs the same in all.
    The shares are the batch's own (in data-parallel training, each process's)."""
    valid = valid.to(target.dtype)
    if power == 0:
        return valid
    band = torch.bucketize(target, torch.tensor(RANGE_EDGES_M, dtype=target.dtype, device=target.device))
    counts = torch.zeros(len(RANGE_EDGES_M) + 1, dtype=target.dtype, device=target.device)
    counts.scatter_add_(0, band.flatten(), valid.flatten())
    share = counts / counts.sum().clamp_min(1)
    w = share.clamp_min(1e-12).pow(-power)[band] * valid
    return (w * valid.sum() / w.sum().clamp_min(1e-12)).detach()


def scale_invariant_log_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    valid: torch.Tensor,
    lam: float = 0.5,
    eps: float = 1e-6,
    weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """Eigen et al.'s scale-invariant log loss, mean over images of
    (1/n) sum d_i^2 - (lam / n^2) (sum d_i)^2 with d = log pred - log target on valid pixels;
    with `weight` (per pixel, e.g. range_balance_weights), the weighted sums and n = sum w_i."""
    w = valid if weight is None else weight * valid
    d = torch.log(pred.clamp_min(eps)) - torch.log(target.clamp_min(eps))
    n = w.flatten(1).sum(1).clamp_min(1e-12 if weight is not None else 1)
    s1 = (w * d**2).flatten(1).sum(1) / n
    s2 = (w * d).flatten(1).sum(1) ** 2 / n**2
    return (s1 - lam * s2).mean()


def expected_depth(logits: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """(B, K, H, W) bin logits and (K,) bin centres in metres -> (B, 1, H, W) sum_j p_j c_j."""
    p = torch.softmax(logits, dim=1)
    return (p * centres.view(1, -1, 1, 1)).sum(1, keepdim=True)


def masked_mean(values: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean of `values` over the valid pixels of the batch.

    In data-parallel training the pixel count is the mean count over the processes, so that the
    processes' averaged gradient is exactly the gradient of the mean over the whole global batch
    (each process's own count would weight its pixels differently)."""
    return (values * valid).sum() / _count_over_processes(valid.sum()).clamp_min(1)


def _count_over_processes(count: torch.Tensor) -> torch.Tensor:
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return count
    total = count.detach().to(torch.float64).clone()
    dist.all_reduce(total)
    return (total / dist.get_world_size()).to(count.dtype if count.is_floating_point() else torch.float32)


def masked_l1(
    pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, weight: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean |pred - target| over the valid pixels; with `weight` (mean 1 over them, e.g.
    range_balance_weights), the weighted mean."""
    error = torch.abs(pred - target)
    return masked_mean(error if weight is None else error * weight, valid)
