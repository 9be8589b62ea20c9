"""Multi-modal auto-encoders (after Cadena et al., "Multi-modal auto-encoders as joint estimators
for robotics scene understanding"): depth and semantics estimated together from whatever inputs are
present.

Nine channels at a low resolution (60x18, 120x36, 240x72): RGB, depth and five binary masks
(ground, object, building, vegetation, sky). The depth channel is log(d / depth_ref_m) (the default)
or the paper's inverse depth 1/d - 1/depth_ref_m (`depth_target = "inverse"`), 0 where invalid or
missing. Fully connected ReLU encoders, sigmoid decoders for RGB and semantics, a linear decoder for
depth whose squared-error loss counts valid pixels only.

Why log by default: with inverse depth a small error near 0 (far surfaces) decodes to the 1000 m
clamp, salt-and-pepper at the far plane; on the demo's test split mae-full scored abs_rel 4.2 and
rmse 367 m that way, and log depth is what the squared error should weigh evenly from 1 m to 1000 m
(docs/results.md has the measurement). Training is denoising (10% of input pixels zeroed) and with
modalities missing (RGB only in and everything out; depth missing; semantics missing).

- mae-flat: all channels concatenated into one encoder;
- mae-full: one encoder per modality, the five semantic encoders joined into a shared semantic
  code first, then a shared layer over the RGB, depth and semantic codes;
- rgb2sd / rgb2d: RGB in, depth and semantics (or depth only) out.

Stage-wise training, as the paper builds the stacked models (per-modality models only: mae-full,
rgb2sd): `channels` trains one denoising auto-encoder per channel (each modality's encoder, each
semantic mask's encoder, with a temporary decoder of its own), `semantic` (mae-full) the shared
semantic code over the frozen mask encoders, `stack` only the new parameters (shared layer and
decoders) over the frozen pre-trained encoders, and `all` everything (the default update).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import FarsightError
from ..render.camera import CAMERA_CHANNELS, ground_log_depth
from . import register
from .base import DepthModel
from .losses import masked_mean

# semantic mask order of the paper -> our class ids
MASK_CLASSES = (1, 4, 2, 3, 0)  # ground, object, building, vegetation, sky
MODES = ("all", "rgb-only", "no-depth", "no-semantics")
INPUT_SETS = {
    "rgb": ("rgb",),
    "rgb,sem": ("rgb", "sem"),
    "rgb,sparse-depth": ("rgb", "sparse-depth"),
    "rgb,sem,sparse-depth": ("rgb", "sem", "sparse-depth"),
    "rgb,partial-sem": ("rgb", "partial-sem"),
    "rgb,noisy-sparse-depth": ("rgb", "noisy-sparse-depth"),
}
"""the inputs an auto-encoder is evaluated with (eval --inputs; a recipe's eval_inputs)"""
SPARSE_DEPTH_NOISE = 0.05
"""relative standard deviation of "noisy-sparse-depth" (visual-odometry-like)"""


def evaluation_batch(item: dict, inputs: str) -> tuple[dict[str, torch.Tensor], tuple[str, ...]]:
    """One test frame as `predict` takes it under input set `inputs`: sparse depth at its
    Shi-Tomasi corners, with noise drawn from the frame's key (the same for every run)."""
    import zlib

    if inputs not in INPUT_SETS:
        raise FarsightError.about("inputs", f"inputs {inputs!r}: choose one of {', '.join(INPUT_SETS)}")
    batch = {k: item[k][None] for k in ("rgb", "depth", "valid", "semantics")}
    given = INPUT_SETS[inputs]
    if {"sparse-depth", "noisy-sparse-depth"} & set(given):
        mask = corner_mask(item["rgb"].numpy())
        batch["sparse_mask"] = torch.from_numpy(mask)[None, None].float()
        rng = np.random.default_rng(zlib.crc32(item["key"].encode()))
        noise = 1.0 + SPARSE_DEPTH_NOISE * rng.standard_normal(mask.shape)
        batch["depth_noise"] = torch.from_numpy(noise.astype(np.float32))[None, None]
    return batch, given


@dataclass(frozen=True)
class MaeConfig:
    hidden: int = 1024
    """units of each encoder and of the shared layer"""
    semantic_code: int = 256
    """units of each semantic mask's encoder (mae-full)"""
    corruption: float = 0.1
    """fraction of input pixels zeroed while training (denoising)"""
    missing_modalities: bool = True
    """train with modalities missing: all / RGB only / no depth / no semantics, drawn per sample"""
    depth_target: Literal["log", "inverse"] = "log"
    """the depth channel: log(d / depth_ref_m), or the paper's inverse depth 1/d - 1/depth_ref_m"""
    depth_ref_m: float = 20.0
    """the depth that encodes as 0 (a missing or unknown depth reads as this)"""
    train_sparse_depth: bool = False
    """also train with depth given only at Shi-Tomasi corners (a fifth missing-modality mode)"""
    ground_prior: bool = False
    """give the encoder the camera channels (render.camera.camera_channels; never corrupted or
    missing: the pose is known) and blend the depth decoder's output with the ground plane's depth
    along each ray by a gate it learns per pixel: depth channel = s g + (1 - s) y, s = sigmoid(a
    gate decoder). The cnn's and cgan's ground_prior for the auto-encoders; needs the camera's
    height and pitch at test time"""
    lr: float = 1e-3


def encode_depth(depth: torch.Tensor, config: MaeConfig) -> torch.Tensor:
    """Metres -> the depth channel (see MaeConfig.depth_target)."""
    d = depth.clamp(0.1, 1000.0)
    if config.depth_target == "log":
        return torch.log(d / config.depth_ref_m)
    return 1.0 / d - 1.0 / config.depth_ref_m


def decode_depth(channel: torch.Tensor, config: MaeConfig) -> torch.Tensor:
    """The depth channel -> metres in [0.1, 1000]."""
    if config.depth_target == "log":
        d = config.depth_ref_m * torch.exp(channel.clamp(max=math.log(1000.0 / config.depth_ref_m)))
    else:
        d = 1.0 / (channel + 1.0 / config.depth_ref_m).clamp_min(1e-3)
    return d.clamp(0.1, 1000.0)


def modalities(batch: dict[str, torch.Tensor], config: MaeConfig) -> dict[str, torch.Tensor]:
    """rgb (B, 3, H, W), depth (B, 1, H, W) (the encoded channel, 0 where invalid), sem (B, 5, H, W),
    valid (B, 1, H, W)."""
    depth, valid = batch["depth"], batch["valid"]
    enc = torch.where(valid, encode_depth(depth, config), torch.zeros_like(depth))
    sem = torch.stack([(batch["semantics"] == c).float() for c in MASK_CLASSES], dim=1)
    return {"rgb": batch["rgb"], "depth": enc, "sem": sem, "valid": valid.float()}


class MultiModalAE(DepthModel):
    predicts = ("depth", "semantics")
    takes_partial_inputs = True
    inputs: tuple[str, ...] = ("rgb", "depth", "sem")
    outputs: tuple[str, ...] = ("rgb", "depth", "sem")
    shared_per_modality = True
    max_pixels = 240 * 72
    min_size = 8
    native_size = (60, 18)

    def __init__(self, config: MaeConfig, size: tuple[int, int], lr: float | None = None) -> None:
        super().__init__(config, size, lr)
        self.needs_camera = config.ground_prior
        w, h = size
        if w * h > self.max_pixels:
            raise FarsightError(
                f"model {self.registry_name} is fully connected: at most {self.max_pixels} pixels "
                f"(240x72), got {w}x{h}"
            )
        n = w * h
        self.n = n
        chans = {"rgb": 3, "depth": 1, "sem": 5}
        hid, sc = config.hidden, config.semantic_code
        if self.shared_per_modality:
            enc = {}
            for m in self.inputs:
                if m == "sem":
                    enc["sem_masks"] = nn.ModuleList([nn.Linear(n, sc) for _ in range(5)])
                    enc["sem"] = nn.Linear(5 * sc, hid)
                else:
                    enc[m] = nn.Linear(chans[m] * n, hid)
            if self.needs_camera:
                enc["camera"] = nn.Linear(CAMERA_CHANNELS * n, hid)
            self.encoders = nn.ModuleDict(enc)
            self.shared = nn.Linear(hid * (len(self.inputs) + self.needs_camera), hid)
        else:
            flat = sum(chans[m] for m in self.inputs) + (CAMERA_CHANNELS if self.needs_camera else 0)
            self.encoders = nn.ModuleDict({"all": nn.Linear(flat * n, hid)})
            self.shared = nn.Linear(hid, hid)
        self.decoders = nn.ModuleDict({m: nn.Linear(hid, chans[m] * n) for m in self.outputs})
        if self.needs_camera:
            self.gate = nn.Linear(hid, n)  # the ground prior's per-pixel gate (logits)
        if self.shared_per_modality:
            # temporary decoders of the stage-wise pre-training (one per channel auto-encoder)
            pre = {m: nn.Linear(hid, chans[m] * n) for m in self.inputs if m != "sem"}
            if "sem" in self.inputs:
                pre["sem_masks"] = nn.ModuleList([nn.Linear(sc, n) for _ in range(5)])
                pre["sem"] = nn.Linear(hid, 5 * sc)
            self.pre_decoders = nn.ModuleDict(pre)
        self.stage = "all"
        self._opt = torch.optim.Adam(self.parameters(), lr=lr if lr is not None else config.lr)

    def encode(self, x: dict[str, torch.Tensor], camera: torch.Tensor | None = None) -> torch.Tensor:
        b = next(iter(x.values())).shape[0]
        camera = self.camera_for(camera, "ground_prior")
        camera = camera.float() if camera is not None else None
        if not self.shared_per_modality:
            parts = [x[m].reshape(b, -1) for m in self.inputs]
            parts += [camera.reshape(b, -1)] if camera is not None else []
            return F.relu(self.shared(F.relu(self.encoders["all"](torch.cat(parts, dim=1)))))
        codes = []
        for m in self.inputs:
            if m == "sem":
                masks = [
                    F.relu(lin(x["sem"][:, i].reshape(b, -1)))
                    for i, lin in enumerate(self.encoders["sem_masks"])
                ]
                codes.append(F.relu(self.encoders["sem"](torch.cat(masks, dim=1))))
            else:
                codes.append(F.relu(self.encoders[m](x[m].reshape(b, -1))))
        if camera is not None:
            codes.append(F.relu(self.encoders["camera"](camera.reshape(b, -1))))
        return F.relu(self.shared(torch.cat(codes, dim=1)))

    def forward(
        self, x: dict[str, torch.Tensor], camera: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        b = next(iter(x.values())).shape[0]
        h, w = self.size[1], self.size[0]
        code = self.encode(x, camera)
        out = {}
        for m, dec in self.decoders.items():
            y = dec(code).reshape(b, -1, h, w)
            out[m] = y if m == "depth" else torch.sigmoid(y)  # linear decoder for depth
        if self.needs_camera:  # the ground prior: blend with the ground plane's depth channel
            ground = torch.exp(ground_log_depth(camera.float()))
            gate = torch.sigmoid(self.gate(code).reshape(b, 1, h, w))
            out["depth"] = gate * encode_depth(ground, self.config) + (1 - gate) * out["depth"]
        return out

    def _inputs(self, mods, mode: str, corrupt: bool, gen: torch.Generator | None = None):
        x = {m: mods[m].clone() for m in self.inputs}
        if mode in ("rgb-only", "no-depth") and "depth" in x:
            x["depth"].zero_()
        if mode in ("rgb-only", "no-semantics") and "sem" in x:
            x["sem"].zero_()
        if mode == "sparse-depth" and "depth" in x:
            for i in range(x["depth"].shape[0]):
                corners = corner_mask(mods["rgb"][i].detach().cpu().numpy())
                x["depth"][i] *= torch.from_numpy(corners).to(x["depth"].dtype)
        if corrupt and self.config.corruption > 0:
            for m in x:
                draw = torch.rand(x[m].shape[0], 1, *x[m].shape[2:], generator=gen)  # CPU generator
                keep = (draw >= self.config.corruption).to(x[m].device)
                x[m] = x[m] * keep
        return x

    def loss(self, out, mods) -> dict[str, torch.Tensor]:
        terms = {}
        if "rgb" in out:
            terms["rgb"] = F.mse_loss(out["rgb"], mods["rgb"])
        if "depth" in out:
            v = mods["valid"]
            terms["depth"] = masked_mean((out["depth"] - mods["depth"]) ** 2, v)
        if "sem" in out:
            terms["sem"] = F.binary_cross_entropy(out["sem"], mods["sem"])
        return terms

    @property
    def stage_names(self) -> tuple[str, ...]:
        if not self.shared_per_modality:
            return ()
        return (
            ("channels", "semantic", "stack", "all") if "sem" in self.inputs else ("channels", "stack", "all")
        )

    def set_stage(self, stage: str) -> None:
        from ..errors import FarsightError

        if stage not in self.stage_names:
            raise FarsightError(
                f"model {self.registry_name} has no stage {stage!r}; stages: "
                f"{', '.join(self.stage_names) or 'none (trained in one stage)'}"
            )
        self.stage = stage
        trainable = {
            "channels": lambda n: (
                n.startswith(("encoders.", "pre_decoders."))
                and not n.startswith(("encoders.sem.", "pre_decoders.sem.", "encoders.camera."))
            ),
            "semantic": lambda n: n.startswith(("encoders.sem.", "pre_decoders.sem.")),
            "stack": lambda n: n.startswith(("shared.", "decoders.", "gate.", "encoders.camera.")),
            "all": lambda n: not n.startswith("pre_decoders."),
        }[stage]
        for name, p in self.named_parameters():
            p.requires_grad_(trainable(name))

    def _pretrain_loss(self, x, mods) -> dict[str, torch.Tensor]:
        """Per-channel (or semantic-code) denoising auto-encoders: reconstruct the clean channel."""
        b = mods["rgb"].shape[0]
        h, w = self.size[1], self.size[0]
        terms = {}
        if self.stage == "channels":
            for m in self.inputs:
                if m == "sem":
                    loss = 0.0
                    for i, (enc, dec) in enumerate(
                        zip(self.encoders["sem_masks"], self.pre_decoders["sem_masks"], strict=True)
                    ):
                        code = F.relu(enc(x["sem"][:, i].reshape(b, -1)))
                        loss = loss + F.binary_cross_entropy(
                            torch.sigmoid(dec(code)), mods["sem"][:, i].reshape(b, -1)
                        )
                    terms["sem"] = loss / 5
                    continue
                y = self.pre_decoders[m](F.relu(self.encoders[m](x[m].reshape(b, -1)))).reshape(b, -1, h, w)
                if m == "depth":
                    v = mods["valid"]
                    terms["depth"] = masked_mean((y - mods["depth"]) ** 2, v)
                else:
                    terms[m] = F.mse_loss(torch.sigmoid(y), mods[m])
        else:  # semantic: the shared semantic code over the frozen mask encoders
            masks = [
                F.relu(lin(x["sem"][:, i].reshape(b, -1))) for i, lin in enumerate(self.encoders["sem_masks"])
            ]
            code = F.relu(self.encoders["sem"](torch.cat(masks, dim=1)))
            rec = self.pre_decoders["sem"](code)
            terms["sem_code"] = F.mse_loss(rec, torch.cat(masks, dim=1).detach())
        return terms

    def train_step(self, batch):
        self.train()
        mods = modalities(batch, self.config)
        b = mods["rgb"].shape[0]
        pretraining = self.stage in ("channels", "semantic")  # denoising only: every channel present
        choices = MODES + (("sparse-depth",) if self.config.train_sparse_depth else ())
        modes = [
            choices[int(torch.randint(len(choices), (1,), generator=self.rng))]
            if self.config.missing_modalities and not pretraining
            else "all"
            for _ in range(b)
        ]
        xs = [
            self._inputs({k: v[i : i + 1] for k, v in mods.items()}, modes[i], corrupt=True, gen=self.rng)
            for i in range(b)
        ]
        x = {m: torch.cat([xi[m] for xi in xs]) for m in self.inputs}
        terms = (
            self._pretrain_loss(x, mods)
            if self.stage in ("channels", "semantic")
            else self.loss(self(x, batch.get("camera")), mods)
        )
        loss = sum(terms.values())
        self._opt.zero_grad(set_to_none=True)
        self.optimize(self._opt, loss)
        return {"loss": float(loss.detach()), **{k: float(v.detach()) for k, v in terms.items()}}

    def optimizers(self):
        return {"main": self._opt}

    # inference with any subset of inputs (the rest zero, as in training)
    def predict(
        self, batch: dict[str, torch.Tensor], given: tuple[str, ...] = ("rgb",)
    ) -> dict[str, torch.Tensor]:
        """Estimate from the inputs in `given`: rgb, sem, depth (all of it), partial-sem (ground and
        object masks only), sparse-depth (depth where batch["sparse_mask"] is 1), noisy-sparse-depth
        (the same, with depth multiplied by batch["depth_noise"], as from visual odometry). Missing
        inputs are zero. A model with ground_prior takes batch["camera"] as well (not an input
        that can be missing: the pose is known)."""
        if "noisy-sparse-depth" in given:
            batch = {**batch, "depth": batch["depth"] * batch["depth_noise"]}
        mods = modalities(batch, self.config) if "depth" in batch else {"rgb": batch["rgb"]}
        b, _, h, w = batch["rgb"].shape
        shapes = {"rgb": (b, 3, h, w), "depth": (b, 1, h, w), "sem": (b, 5, h, w)}
        wanted = {
            "rgb": "rgb" in given,
            "depth": bool({"depth", "sparse-depth", "noisy-sparse-depth"} & set(given)),
            "sem": bool({"sem", "partial-sem"} & set(given)),
        }
        x = {m: mods[m].clone() if wanted[m] and m in mods else torch.zeros(shapes[m]) for m in self.inputs}
        if "depth" in x and {"sparse-depth", "noisy-sparse-depth"} & set(given):
            x["depth"] = x["depth"] * batch["sparse_mask"]
        if "sem" in x and "partial-sem" in given:
            x["sem"][:, 2:] = 0.0  # keep ground (0) and object (1) masks only
        out = self(x, batch.get("camera"))
        res = {}
        if "depth" in out:
            res["depth"] = decode_depth(out["depth"], self.config)
        if "sem" in out:
            res["semantics"] = torch.tensor(MASK_CLASSES)[out["sem"].argmax(1)]
        return res

    def predict_depth(self, rgb, camera=None):
        return self.predict({"rgb": rgb, "camera": camera})["depth"]

    def predict_semantics(self, rgb, camera=None):
        return self.predict({"rgb": rgb, "camera": camera})["semantics"]


@register("mae-flat", MaeConfig)
class MaeFlat(MultiModalAE):
    shared_per_modality = False


@register("mae-full", MaeConfig)
class MaeFull(MultiModalAE):
    pass


@register("rgb2sd", MaeConfig)
class Rgb2SD(MultiModalAE):
    inputs = ("rgb",)
    outputs = ("rgb", "depth", "sem")


@register("rgb2d", MaeConfig)
class Rgb2D(MultiModalAE):
    predicts = ("depth",)
    inputs = ("rgb",)
    outputs = ("depth",)


def corner_mask(rgb: np.ndarray, n: int = 50, window: int = 2) -> np.ndarray:
    """(H, W) bool: the n strongest Shi-Tomasi corners (min eigenvalue of the structure tensor, scipy)
    of an (H, W, 3) or (3, H, W) image, one per 3x3 neighbourhood."""
    from scipy import ndimage

    img = np.asarray(rgb, np.float64)
    if img.shape[0] == 3:
        img = img.transpose(1, 2, 0)
    g = img.mean(axis=2)
    gx, gy = ndimage.sobel(g, 1), ndimage.sobel(g, 0)
    sxx = ndimage.uniform_filter(gx * gx, 2 * window + 1)
    syy = ndimage.uniform_filter(gy * gy, 2 * window + 1)
    sxy = ndimage.uniform_filter(gx * gy, 2 * window + 1)
    tr, det = sxx + syy, sxx * syy - sxy**2
    score = tr / 2 - np.sqrt(np.maximum(tr**2 / 4 - det, 0))
    peaks = (score == ndimage.maximum_filter(score, 3)) & (score > 0)
    idx = np.flatnonzero(peaks.ravel())
    best = idx[np.argsort(score.ravel()[idx])[::-1][:n]]
    mask = np.zeros(g.size, bool)
    mask[best] = True
    return mask.reshape(g.shape)
