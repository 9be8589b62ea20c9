"""pix2pix conditional GAN for depth (FarSight's second baseline).

Generator: a U-Net with skip connections (`levels` stride-2 stages; dropout 0.5 in the three
innermost decoder stages, as pix2pix). Discriminator: the 70x70 PatchGAN (C64-C128-C256-C512, 4x4
kernels) on (RGB, depth) pairs. Loss: `gan_weight` x vanilla GAN + `l1_weight` x L1 on valid pixels
(pix2pix: 1 and 100; here 0.05 and 100); Adam lr 1e-3 (pix2pix: 2e-4), beta1 0.5. Depth is the
target image: log depth between min_depth_m and max_depth_m mapped to [-1, 1] (the default), or
linear depth / max_depth_m (the paper). The defaults were chosen by measurement on the demo
(docs/results.md): linear depth, the paper's rate and full adversarial weight scored abs_rel 0.54.
Inputs whose sides are not multiples of 2^levels are reflect-padded to the next multiple and the
output cropped back. The alternating D/G updates live in `train_step`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from ..render.camera import CAMERA_CHANNELS, ground_log_depth
from . import register
from .base import DepthModel
from .losses import masked_l1, range_balance_weights


@dataclass(frozen=True)
class CganConfig:
    target: Literal["linear", "log"] = "log"
    """log depth (the default, by measurement: docs/results.md) or the paper's depth / max_depth_m"""
    max_depth_m: float = 1000.0
    min_depth_m: float = 0.1
    levels: int = 5
    """U-Net stride-2 stages (pix2pix at 256 px uses 8)"""
    ngf: int = 32
    ndf: int = 32
    l1_weight: float = 100.0
    gan_weight: float = 0.05
    """weight of the adversarial term (pix2pix: 1; 0: the U-Net trained on L1 alone). At 1 the
    discriminator wins outright (its loss falls to 0.001) and the generator's far-field depth follows
    it: rmse 44 m against 21 m at 0.05 on the demo (docs/results.md)"""
    range_balance: float = 0.0
    """level the L1 term over the depth bands (as the cnn's range_balance): a pixel weighs (its
    band's share of the batch's pixels)^-range_balance; 0: every pixel alike"""
    dropout: float = 0.5
    """dropout in the three innermost decoder stages (pix2pix: 0.5)"""
    tanh_output: bool = True
    """squash the generator's output with tanh (pix2pix); False: a linear output, clamped to the
    depth range only when decoded"""
    lr: float = 1e-3
    """pix2pix: 2e-4, which at a CPU run's length (a few hundred steps) leaves the U-Net far from fit"""
    beta1: float = 0.5
    ground_prior: bool = False
    """give the generator the camera channels (render.camera.camera_channels) and let it blend
    its image with the ground plane's depth along each ray by a gate it learns per pixel: image
    = s g + (1 - s) y in the target space, s = sigmoid(a second output channel). The cnn's
    ground_prior for the GAN; needs the camera's height and pitch at test time"""

    def __post_init__(self) -> None:
        from ..config import check_range

        check_range("range_balance", self.range_balance, 0.0, 2.0)


def _down(cin, cout, norm=True):
    layers = [nn.Conv2d(cin, cout, 4, 2, 1)]
    if norm:
        layers.append(nn.InstanceNorm2d(cout, affine=True))
    layers.append(nn.LeakyReLU(0.2, inplace=True))
    return nn.Sequential(*layers)


def _up(cin, cout, dropout: float):
    layers = [nn.ConvTranspose2d(cin, cout, 4, 2, 1), nn.InstanceNorm2d(cout, affine=True)]
    if dropout > 0:
        layers.append(nn.Dropout(dropout))
    layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class UNet(nn.Module):
    def __init__(
        self,
        levels: int,
        ngf: int,
        dropout: float = 0.5,
        tanh_output: bool = True,
        in_channels: int = 3,
        out_channels: int = 1,
    ) -> None:
        super().__init__()
        self.tanh_output = tanh_output
        chans = [min(ngf * 2**i, ngf * 8) for i in range(levels)]
        self.downs = nn.ModuleList(
            [_down(in_channels if i == 0 else chans[i - 1], chans[i], norm=i > 0) for i in range(levels)]
        )
        ups = []
        for i in reversed(range(1, levels)):
            cin = chans[i] if i == levels - 1 else chans[i] * 2
            ups.append(_up(cin, chans[i - 1], dropout=dropout if i >= levels - 3 else 0.0))
        self.ups = nn.ModuleList(ups)
        self.out = nn.ConvTranspose2d(chans[0] * 2, out_channels, 4, 2, 1)

    def forward(self, x):
        skips = []
        for d in self.downs:
            x = d(x)
            skips.append(x)
        x = skips.pop()
        for u in self.ups:
            x = torch.cat([u(x), skips.pop()], dim=1)
        y = self.out(x)
        if not self.tanh_output:
            return y
        return torch.cat([torch.tanh(y[:, :1]), y[:, 1:]], dim=1)  # the image; further channels raw


class PatchGAN(nn.Module):
    """70x70 receptive field: three stride-2 4x4 convolutions, one stride-1, then a 1-channel map."""

    def __init__(self, ndf: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(4, ndf, 4, 2, 1),
            nn.LeakyReLU(0.2, True),
            nn.Conv2d(ndf, ndf * 2, 4, 2, 1),
            nn.InstanceNorm2d(ndf * 2, affine=True),
            nn.LeakyReLU(0.2, True),
            nn.Conv2d(ndf * 2, ndf * 4, 4, 2, 1),
            nn.InstanceNorm2d(ndf * 4, affine=True),
            nn.LeakyReLU(0.2, True),
            nn.Conv2d(ndf * 4, ndf * 8, 4, 1, 1),
            nn.InstanceNorm2d(ndf * 8, affine=True),
            nn.LeakyReLU(0.2, True),
            nn.Conv2d(ndf * 8, 1, 4, 1, 1),
        )

    def forward(self, rgb, depth):
        return self.net(torch.cat([rgb * 2 - 1, depth], dim=1))


@register("cgan", CganConfig)
class DepthPix2Pix(DepthModel):
    def __init__(self, config: CganConfig, size: tuple[int, int], lr: float | None = None) -> None:
        super().__init__(config, size, lr)
        self.needs_camera = config.ground_prior
        self.generator = UNet(
            config.levels,
            config.ngf,
            config.dropout,
            config.tanh_output,
            in_channels=3 + (CAMERA_CHANNELS if config.ground_prior else 0),
            out_channels=2 if config.ground_prior else 1,
        )
        self.discriminator = PatchGAN(config.ndf)
        rate = lr if lr is not None else config.lr
        self._g = torch.optim.Adam(self.generator.parameters(), lr=rate, betas=(config.beta1, 0.999))
        self._d = torch.optim.Adam(self.discriminator.parameters(), lr=rate, betas=(config.beta1, 0.999))
        self._multiple = 2**config.levels

    # depth <-> the generator's [-1, 1] image
    def encode(self, depth: torch.Tensor) -> torch.Tensor:
        c = self.config
        if c.target == "log":
            lo, hi = math.log(c.min_depth_m), math.log(c.max_depth_m)
            x = (torch.log(depth.clamp(c.min_depth_m, c.max_depth_m)) - lo) / (hi - lo)
        else:
            x = depth.clamp(0, c.max_depth_m) / c.max_depth_m
        return torch.where(depth > 0, x * 2 - 1, torch.full_like(depth, -1.0))

    def decode(self, img: torch.Tensor) -> torch.Tensor:
        c = self.config
        x = ((img + 1) / 2).clamp(0, 1)
        if c.target == "log":
            lo, hi = math.log(c.min_depth_m), math.log(c.max_depth_m)
            return torch.exp(lo + x * (hi - lo))
        return (x * c.max_depth_m).clamp_min(1e-3)

    def _generate(self, rgb: torch.Tensor, camera: torch.Tensor | None = None) -> torch.Tensor:
        h, w = rgb.shape[-2:]
        x = rgb * 2 - 1
        camera = self.camera_for(camera, "ground_prior")
        if camera is not None:
            x = torch.cat([x, camera.to(x.dtype)], dim=1)
        ph, pw = (-h) % self._multiple, (-w) % self._multiple
        x = F.pad(x, (0, pw, 0, ph), mode="reflect") if ph or pw else x
        y = self.generator(x)[..., :h, :w]
        if not self.config.ground_prior:
            return y
        ground = torch.exp(ground_log_depth(camera.to(y.dtype)))
        gate = torch.sigmoid(y[:, 1:2])
        return gate * self.encode(ground) + (1 - gate) * y[:, :1]

    def predict_depth(self, rgb, camera=None):
        return self.decode(self._generate(rgb, camera))

    def optimizers(self):
        return {"generator": self._g, "discriminator": self._d}

    def train_step(self, batch):
        self.train()
        rgb, valid = batch["rgb"], batch["valid"]
        real = self.encode(batch["depth"])
        fake = self._generate(rgb, batch.get("camera"))
        # discriminator: real pairs -> 1, generated pairs -> 0
        d_real = self.discriminator(rgb, real)
        d_fake = self.discriminator(rgb, fake.detach())
        loss_d = 0.5 * (
            F.binary_cross_entropy_with_logits(d_real, torch.ones_like(d_real))
            + F.binary_cross_entropy_with_logits(d_fake, torch.zeros_like(d_fake))
        )
        self._d.zero_grad(set_to_none=True)
        self.optimize(self._d, loss_d)
        # generator: fool the discriminator and stay close to the truth where it exists
        d_fake = self.discriminator(rgb, fake)
        loss_gan = F.binary_cross_entropy_with_logits(d_fake, torch.ones_like(d_fake))
        balance = self.config.range_balance
        weight = range_balance_weights(batch["depth"], valid, balance) if balance else None
        loss_l1 = masked_l1(fake, real, valid, weight)
        loss_g = self.config.gan_weight * loss_gan + self.config.l1_weight * loss_l1
        self._g.zero_grad(set_to_none=True)
        self.optimize(self._g, loss_g)
        return {
            "loss": float(loss_g.detach()),
            "g_gan": float(loss_gan.detach()),
            "g_l1": float(loss_l1.detach()),
            "d": float(loss_d.detach()),
        }
