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


def build(name: str, config: dict[str, Any] | None, size: tuple[int, int], lr: float | None = None):
    cls_config = config_class(name)
    cfg = from_mapping(cls_config, config or {}, f"model {name} config")
    cls = _REGISTRY[name][0]
    return cls(cfg, size, lr)
