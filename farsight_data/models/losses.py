"""Losses shared by the depth models."""

from __future__ import annotations

import torch


def scale_invariant_log_loss(
    pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, lam: float = 0.5, eps: float = 1e-6
) -> torch.Tensor:
    """Eigen et al.'s scale-invariant log loss, mean over images of
    (1/n) sum d_i^2 - (lam / n^2) (sum d_i)^2 with d = log pred - log target on valid pixels."""
    d = (torch.log(pred.clamp_min(eps)) - torch.log(target.clamp_min(eps))) * valid
    n = valid.flatten(1).sum(1).clamp_min(1)
    s1 = (d**2).flatten(1).sum(1) / n
    s2 = d.flatten(1).sum(1) ** 2 / n**2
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


def masked_l1(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    return masked_mean(torch.abs(pred - target), valid)
