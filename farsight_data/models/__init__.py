"""Model registry: every trainable model registers under a name with its own small config.

    @register("cnn", CnnConfig)
    class BinnedMultiScaleCNN(DepthModel): ...

`build(name, config_dict, size)` makes one; `names()` lists them. Models own their optimisers and
their update rule (`train_step`), so the GAN's alternating updates live in the GAN, and one loop
trains every model.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..config import from_mapping
from ..errors import FarsightError

_REGISTRY: dict[str, tuple[type, type]] = {}
_MODULES = ("cnn", "cgan", "seg", "mae")


def register(name: str, config_cls: type) -> Callable[[type], type]:
    def wrap(cls: type) -> type:
        _REGISTRY[name] = (cls, config_cls)
        cls.registry_name = name
        return cls

    return wrap


def _load_all() -> None:
    for m in _MODULES:
        importlib.import_module(f"{__name__}.{m}")


def names() -> list[str]:
    _load_all()
    return sorted(_REGISTRY)


def config_class(name: str) -> type:
    _load_all()
    if name not in _REGISTRY:
        raise FarsightError(f"unknown model {name!r}; registered: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name][1]


def native_size(name: str) -> tuple[int, int]:
    """(width, height) the model trains at when no size is given."""
    config_class(name)
    return tuple(_REGISTRY[name][0].native_size)


MAX_TRAIN_SIDE = 4096
"""largest training image side: a 100000x100000 size once tried to allocate it"""


def resolve_size(name: str, width: int | None, height: int | None) -> tuple[int, int]:
    """The size to train `name` at: both given, or neither (the model's native size)."""
    if (width is None) != (height is None):
        w, h = native_size(name)
        raise FarsightError(f"give both width and height, or neither (model {name}'s native size is {w}x{h})")
    if width is not None and not (8 <= width <= MAX_TRAIN_SIDE and 8 <= height <= MAX_TRAIN_SIDE):
        raise FarsightError(
            f"training size {width}x{height}: each side must be 8 to {MAX_TRAIN_SIDE} pixels "
            "(the renders are 640x480)"
        )
    return (width, height) if width is not None else native_size(name)


def load_run_model(run_dir: Path):
    """The trained model of a run directory (config.json + checkpoint.pt), in eval mode. Here, not
    in learn, so that a model built on another run's (seg's frozen depth network) needs no import
    of the training side."""
    from ..fileio import read_json
    from .checkpoint import load_checkpoint

    run_dir = Path(run_dir)
    cfg = read_json(run_dir / "config.json", "run config")
    ckpt_path = run_dir / "checkpoint.pt"
    if not ckpt_path.exists():
        raise FarsightError(f"{run_dir} has no checkpoint.pt (the run never saved)")
    ckpt = load_checkpoint(ckpt_path)
    train = cfg["train"]
    model = build(train["model"], train["model_config"], tuple(cfg["size"]))
    model.load_state_dict(ckpt["model"])
    model.eval()
    return model


MAX_MODEL_INT = 65_536
"""largest integer setting of a model (a width, a hidden size, a bin count): a recipe's hidden size
of 1e8 once tried to allocate its layers"""


def build(name: str, config: dict[str, Any] | None, size: tuple[int, int], lr: float | None = None):
    """Model `name` from its config mapping, at `size`; integer settings bounded before any layer
    is allocated."""
    import dataclasses

    cls_config = config_class(name)
    cfg = from_mapping(cls_config, config or {}, f"model {name} config")
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if isinstance(value, int) and not isinstance(value, bool) and not (0 <= value <= MAX_MODEL_INT):
            raise FarsightError(f"model {name} config: {f.name} must be in [0, {MAX_MODEL_INT}], got {value}")
    cls = _REGISTRY[name][0]
    return cls(cfg, size, lr)
