"""The binned multi-scale CNN (FarSight's first baseline, after Eigen et al.'s coarse/fine design).

A coarse branch sees the whole image (five stride-2 convolutions, then a fully connected layer on the
globally pooled features, broadcast back), a fine branch keeps local detail at 1/4 resolution; the
head predicts logits over depth bins at 1/4 resolution, upsampled to the input. Depth is the
probability-weighted sum of the bin centres, trained with the scale-invariant log loss on valid
pixels. Bins: the paper's 250 uniform 4 m bins (centres 2 ... 998 m), or log-spaced over 1-1000 m,
which spend resolution where relative error is hardest.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..render.camera import CAMERA_CHANNELS, ground_log_depth
from . import register
from .base import DepthModel
from .losses import expected_depth, range_balance_weights, scale_invariant_log_loss


@dataclass(frozen=True)
class CnnConfig:
    bins: Literal["uniform", "log"] = "uniform"
    """uniform: the paper's 4 m bins; log: log-spaced centres between min_depth_m and max_depth_m"""
    n_bins: int = 250
    max_depth_m: float = 1000.0
    min_depth_m: float = 1.0
    """smallest bin centre of log bins"""
    lam: float = 0.0
    """scale-invariant loss weight (0: plain log L2, the default by measurement; Eigen's 0.5 leaves
    the scale half free, which costs abs_rel and rmse on metric data: docs/results.md)"""
    range_balance: float = 0.0
    """level the loss over the depth bands 0-10, 10-100, 100-250, 250-500 and 500-1000 m: a pixel
    weighs (its band's share of the batch's pixels)^-range_balance; 0: every pixel alike, 1: every
    band alike (losses.range_balance_weights)"""
    camera_input: bool = False
    """also give the network the camera channels (render.camera.camera_channels: each pixel's ray
    height component and the ground plane's depth along it, from the pose and intrinsics every
    sample records): what the ground-plane baseline knows. Off: the paper's monocular RGB input;
    a model trained with it needs the camera's height and pitch at test time too"""
    ground_prior: bool = False
    """bias each pixel's bins towards the ground plane's depth along its ray: logit_k -=
    a (ln c_k - ln g)^2, the strength a >= 0 one more output of the head (a per-pixel gate: large
    where the pixel is ground, 0 where it is not); implies camera_input"""
    width: int = 32
    """channels of the first layer (doubles with depth)"""
    optimizer: Literal["adam", "sgd"] = "adam"
    lr: float = 1e-3
    momentum: float = 0.99
    """SGD momentum (the paper: 0.99 with lr 1e-4)"""

    def __post_init__(self) -> None:
        from ..config import check_range

        check_range("range_balance", self.range_balance, 0.0, 2.0)


def bin_centres(config: CnnConfig) -> torch.Tensor:
    if config.bins == "uniform":
        step = config.max_depth_m / config.n_bins
        return torch.tensor((np.arange(config.n_bins) + 0.5) * step, dtype=torch.float32)
    return torch.tensor(
        np.geomspace(config.min_depth_m, config.max_depth_m, config.n_bins), dtype=torch.float32
    )


def _block(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


@register("cnn", CnnConfig)
class BinnedMultiScaleCNN(DepthModel):
    def __init__(self, config: CnnConfig, size: tuple[int, int], lr: float | None = None) -> None:
        super().__init__(config, size, lr)
        c = config.width
        self.needs_camera = config.camera_input or config.ground_prior
        cin = 3 + (CAMERA_CHANNELS if self.needs_camera else 0)
        self.coarse = nn.Sequential(
            _block(cin, c, 2),
            _block(c, 2 * c, 2),
            _block(2 * c, 4 * c, 2),
            _block(4 * c, 8 * c, 2),
            _block(8 * c, 8 * c, 2),
        )
        self.global_fc = nn.Sequential(nn.Linear(8 * c, 8 * c), nn.ReLU(inplace=True))
        self.fine = nn.Sequential(_block(cin, c, 2), _block(c, 2 * c, 2), _block(2 * c, 2 * c, 1))
        outputs = config.n_bins + int(config.ground_prior)  # the bins' logits (and the prior's gate)
        self.head = nn.Sequential(
            _block(2 * c + 8 * c, 4 * c, 1), _block(4 * c, 4 * c, 1), nn.Conv2d(4 * c, outputs, 1)
        )
        self.register_buffer("centres", bin_centres(config))
        params = self.parameters()
        rate = lr if lr is not None else config.lr
        if config.optimizer == "sgd":
            self._opt = torch.optim.SGD(params, lr=rate, momentum=config.momentum)
        else:
            self._opt = torch.optim.Adam(params, lr=rate)

    def logits(self, rgb: torch.Tensor, camera: torch.Tensor | None = None) -> torch.Tensor:
        x = rgb - 0.5
        camera = self.camera_for(camera, "camera_input (or ground_prior)")
        if camera is not None:
            x = torch.cat([x, camera.to(x.dtype)], dim=1)
        coarse = self.coarse(x)
        g = self.global_fc(coarse.mean(dim=(2, 3)))[:, :, None, None]
        fine = self.fine(x)
        coarse_up = F.interpolate(coarse + g, size=fine.shape[-2:], mode="bilinear", align_corners=False)
        out = self.head(torch.cat([fine, coarse_up], dim=1))
        out = F.interpolate(out, size=rgb.shape[-2:], mode="bilinear", align_corners=False)
        if not self.config.ground_prior:
            return out
        # the prior at every pixel of the input (not the head's 1/4 resolution); its gate upsampled
        strength = F.softplus(out[:, -1:])
        log_ground = ground_log_depth(camera.to(out.dtype))
        return out[:, :-1] - strength * (self.centres.log()[None, :, None, None] - log_ground) ** 2

    def forward(self, rgb: torch.Tensor, camera: torch.Tensor | None = None) -> torch.Tensor:
        return expected_depth(self.logits(rgb, camera), self.centres)

    def predict_depth(self, rgb: torch.Tensor, camera: torch.Tensor | None = None) -> torch.Tensor:
        return self(rgb, camera)

    def optimizers(self):
        return {"main": self._opt}

    def train_step(self, batch):
        self.train()
        pred = self(batch["rgb"], batch.get("camera"))
        balance = self.config.range_balance
        weight = range_balance_weights(batch["depth"], batch["valid"], balance) if balance else None
        loss = scale_invariant_log_loss(pred, batch["depth"], batch["valid"], self.config.lam, weight=weight)
        self._opt.zero_grad(set_to_none=True)
        self.optimize(self._opt, loss)
        return {"loss": float(loss.detach()), "si_log": float(loss.detach())}
