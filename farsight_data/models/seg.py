"""Geometry-guided segmentation: a five-class segmentation CNN trained with cross-entropy plus
lambda x a depth-guided consistency loss (no cost at inference).

    L_h = mean(S'_x exp(-|dD/dx|)) + mean(S'_y exp(-|dD/dy|)),  S'_k = max_c |dS_c/dk|
    L_p = mean_c [ mean(|dS_c/dx| exp(-|dD/dx|)) + mean(|dS_c/dy| exp(-|dD/dy|)) ]   (per-class variant)

S are the softmax class probabilities, D is log depth (scale-free; no surface = 1000 m) from the
ground truth (`depth_source="gt"`) or from a frozen, separately trained depth run (`depth_run`).
Semantic edges where depth has none are penalised. lambda = 0 is the baseline.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from . import register
from .base import DepthModel

N_CLASSES = 5
FAR_M = 1000.0


@dataclass(frozen=True)
class SegConfig:
    consistency: Literal["holistic", "per-class"] = "holistic"
    """L_h (max over classes) or L_p (per class)"""
    lam: float = 0.1
    """weight of the consistency loss (0: the plain segmentation baseline)"""
    depth_source: Literal["gt", "run"] = "gt"
    """the depth the consistency loss follows: the ground truth, or depth_run's predictions"""
    depth_run: str | None = None
    """a training run of a depth model (frozen) when depth_source = "run" """
    width: int = 32
    lr: float = 1e-3

    def __post_init__(self) -> None:
        from pathlib import Path

        from ..errors import FarsightError

        settings = ("depth_source", "depth_run")
        if self.depth_source == "run" and not self.depth_run:
            raise FarsightError.about(
                settings, "depth_source run needs depth_run (a depth model's run directory)"
            )
        if self.depth_run and self.depth_source != "run":
            raise FarsightError.about(settings, "depth_run goes with depth_source run, not gt")
        if self.depth_run and not (Path(self.depth_run) / "checkpoint.pt").is_file():
            raise FarsightError.about(
                "depth_run", f"depth_run {self.depth_run}: not a training run (no checkpoint.pt)"
            )


def log_depth(depth: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W) metres -> log metres, with no surface (0) as the far plane."""
    return torch.log(torch.where(depth > 0, depth, torch.full_like(depth, FAR_M)).clamp_min(1e-3))


def consistency_loss(probs: torch.Tensor, log_d: torch.Tensor, kind: str = "holistic") -> torch.Tensor:
    """probs (B, C, H, W), log_d (B, 1, H, W) -> L_h (holistic) or L_p (per-class)."""
    sx = torch.abs(probs[..., :, 1:] - probs[..., :, :-1])
    sy = torch.abs(probs[..., 1:, :] - probs[..., :-1, :])
    wx = torch.exp(-torch.abs(log_d[..., :, 1:] - log_d[..., :, :-1]))
    wy = torch.exp(-torch.abs(log_d[..., 1:, :] - log_d[..., :-1, :]))
    if kind == "holistic":
        return (sx.amax(1, keepdim=True) * wx).mean() + (sy.amax(1, keepdim=True) * wy).mean()
    return ((sx * wx).mean(dim=(0, 2, 3)) + (sy * wy).mean(dim=(0, 2, 3))).mean()


def _block(cin, cout, stride):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


@register("seg", SegConfig)
class ConsistentSegmentation(DepthModel):
    predicts = ("semantics",)

    def __init__(self, config: SegConfig, size: tuple[int, int], lr: float | None = None) -> None:
        super().__init__(config, size, lr)
        c = config.width
        self.enc1, self.enc2, self.enc3 = _block(3, c, 2), _block(c, 2 * c, 2), _block(2 * c, 4 * c, 2)
        self.dec2, self.dec1 = _block(4 * c + 2 * c, 2 * c, 1), _block(2 * c + c, c, 1)
        self.out = nn.Conv2d(c + 3, N_CLASSES, 3, 1, 1)
        self._opt = torch.optim.Adam(self.parameters(), lr=lr if lr is not None else config.lr)
        self._depth_model = None
        if config.depth_source == "run":  # with its depth_run (SegConfig checks)
            self._depth_model = _frozen_depth(config.depth_run)
            self.needs_camera = self._depth_model.needs_camera  # its batches feed the depth run

    def logits(self, rgb):
        x = rgb - 0.5
        e1 = self.enc1(x)
        e2 = self.enc2(e1)
        e3 = self.enc3(e2)
        d2 = self.dec2(
            torch.cat([F.interpolate(e3, size=e2.shape[-2:], mode="bilinear", align_corners=False), e2], 1)
        )
        d1 = self.dec1(
            torch.cat([F.interpolate(d2, size=e1.shape[-2:], mode="bilinear", align_corners=False), e1], 1)
        )
        up = F.interpolate(d1, size=rgb.shape[-2:], mode="bilinear", align_corners=False)
        return self.out(torch.cat([up, x], 1))

    def predict_semantics(self, rgb, camera=None):
        return self.logits(rgb).argmax(1)  # the camera feeds only its depth run, in training

    def optimizers(self):
        return {"main": self._opt}

    def train_step(self, batch):
        self.train()
        logits = self.logits(batch["rgb"])
        target = batch["semantics"].clone()
        target[target > N_CLASSES - 1] = -100  # 255 = unknown: ignored
        ce = F.cross_entropy(logits, target, ignore_index=-100)
        if self._depth_model is not None:
            with torch.no_grad():
                depth = self._depth_model.predict_depth(batch["rgb"], batch.get("camera"))
        else:
            depth = batch["depth"]
        cons = consistency_loss(torch.softmax(logits, 1), log_depth(depth), self.config.consistency)
        loss = ce + self.config.lam * cons
        self._opt.zero_grad(set_to_none=True)
        self.optimize(self._opt, loss)
        return {"loss": float(loss.detach()), "ce": float(ce.detach()), "consistency": float(cons.detach())}


def _frozen_depth(run_dir: str):
    from pathlib import Path

    from . import load_run_model

    model = load_run_model(Path(run_dir))
    for p in model.parameters():
        p.requires_grad_(False)
    return model
