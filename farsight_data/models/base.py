"""The interface every registered model implements; the training loop knows nothing else."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from ..errors import FarsightError


class DepthModel(nn.Module):
    """A model that owns its optimisers and its update rule.

    size: (width, height) of the input images it is built for.
    """

    registry_name = "?"
    min_size = 32
    native_size: tuple[int, int] = (160, 120)
    """(width, height) it trains and is evaluated at when no size is given"""
    predicts: tuple[str, ...] = ("depth",)
    """what predict_<x> methods the model offers: depth (predict_depth), semantics (predict_semantics)"""
    needs_camera = False
    """whether its batches and predict_depth take the camera channels besides RGB
    (render.camera.camera_channels: the pose's view of the ground; cnn with camera_input, any
    depth model with ground_prior)"""
    takes_partial_inputs = False
    """whether it estimates from inputs besides RGB (mae-*: eval --inputs; models/mae.py)"""
    stage_names: tuple[str, ...] = ()
    """training stages, in order, for models trained stage-wise (empty: one stage)"""
    stage: str | None = None

    def set_stage(self, stage: str) -> None:
        raise FarsightError(f"model {self.registry_name} is trained in one stage (no stage {stage!r})")

    def __init__(self, config: Any, size: tuple[int, int], lr: float | None) -> None:
        super().__init__()
        self.config, self.size = config, size
        w, h = size
        if w < self.min_size or h < self.min_size:
            raise FarsightError(
                f"model {self.registry_name} needs images of at least {self.min_size} px a side, got {w}x{h}"
            )
        self.lr = lr
        self.rng = torch.Generator().manual_seed(0)
        """the model's own random choices (input corruption, masks, modes) draw from this; the
        training loop seeds it (set_seed) and checkpoints its state"""
        self.gradient_sync = None
        """set by the training loop when it runs on several processes: averages gradients in place"""

    def camera_for(self, camera: torch.Tensor | None, option: str) -> torch.Tensor | None:
        """`camera` for a model that needs_camera (None for one that does not); a call without it
        is refused, naming the `option` the model was trained with."""
        if not self.needs_camera:
            return None
        if camera is None:
            raise FarsightError(
                f"this {self.registry_name} was trained with {option}: give it the camera channels "
                "(render.camera.camera_channels) besides the RGB"
            )
        return camera

    def set_seed(self, seed: int) -> None:
        self.rng = torch.Generator().manual_seed(int(seed))

    def optimize(self, optimizer: torch.optim.Optimizer, loss: torch.Tensor) -> None:
        """Backpropagate `loss` and step `optimizer` (its gradients averaged over the processes
        first when training is distributed). Every model's update goes through here."""
        loss.backward()
        if self.gradient_sync is not None:
            self.gradient_sync([p for group in optimizer.param_groups for p in group["params"]])
        optimizer.step()

    def train_step(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """One update on a batch; returns the loss terms (floats) for the log."""
        raise NotImplementedError

    def predict_depth(self, rgb: torch.Tensor, camera: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> (B, 1, H, W) depth in metres; `camera` (B, 2, H, W): the
        camera channels, for a model that needs_camera (others ignore it)."""
        raise NotImplementedError

    def predict_semantics(self, rgb: torch.Tensor, camera: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> (B, H, W) class ids, for a model that predicts semantics;
        `camera` as for predict_depth."""
        raise NotImplementedError

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        raise NotImplementedError

    def optimizer_state(self) -> dict[str, Any]:
        return {name: opt.state_dict() for name, opt in self.optimizers().items()}

    def load_optimizer_state(self, state: dict[str, Any]) -> None:
        for name, opt in self.optimizers().items():
            opt.load_state_dict(state[name])
