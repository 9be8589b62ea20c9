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
from dataclasses import dataclass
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


@dataclass(frozen=True)
class RunInfo:
    """What a run directory's config.json says, read by type (a run folder may come from
    elsewhere: a downloaded run is a file from elsewhere like any other)."""

    model: str
    model_config: dict[str, Any]
    size: tuple[int, int]
    train: dict[str, Any]
    """the run's training settings as written (TrainConfig's fields)"""


def read_run_info(run_dir: Path) -> RunInfo:
    """config.json of `run_dir`, checked: a registered model, its config a table, a size that
    can be allocated."""
    from ..fileio import read_json
    from ..untrusted import integer, table, text

    path = Path(run_dir) / "config.json"
    where = f"{path}:"
    cfg = table(read_json(path, "run config"), f"{where} the document")
    train = table(cfg.get("train"), f"{where} field 'train'")
    model = text(train.get("model"), f"{where} field 'train.model'")
    config_class(model)  # a registered model, or one error naming the registered ones
    model_config = table(train.get("model_config", {}), f"{where} field 'train.model_config'")
    size = cfg.get("size")
    if not isinstance(size, list) or len(size) != 2:
        raise FarsightError(f"{where} field 'size' must be [width, height], got {size!r:.80}")
    w, h = (integer(v, f"{where} field 'size'", 8, MAX_TRAIN_SIDE) for v in size)
    return RunInfo(model, model_config, (w, h), train)


def read_run_split(run_dir: Path) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(train keys, test keys) of split.json in `run_dir`, each a list of sample keys."""
    from ..fileio import read_json
    from ..untrusted import array, text

    path = Path(run_dir) / "split.json"
    doc = read_json(path, "run split")
    if not isinstance(doc, dict):
        raise FarsightError(f"{path}: must be a table with 'train' and 'test' key lists")
    out = []
    for part in ("train", "test"):
        keys = array(doc.get(part), f"{path}: field {part!r}")
        out.append(tuple(text(k, f"{path}: a key in {part!r}", 1000) for k in keys))
    return out[0], out[1]


def load_run_model(run_dir: Path, info: RunInfo | None = None):
    """The trained model of a run directory (config.json + checkpoint.pt), in eval mode; `info`:
    its config.json if already read. Here, not in learn, so that a model built on another run's
    (seg's frozen depth network) needs no import of the training side."""
    from .checkpoint import load_checkpoint

    run_dir = Path(run_dir)
    info = info or read_run_info(run_dir)
    ckpt_path = run_dir / "checkpoint.pt"
    if not ckpt_path.exists():
        raise FarsightError(f"{run_dir} has no checkpoint.pt (the run never saved)")
    ckpt = load_checkpoint(ckpt_path)
    model = build(info.model, info.model_config, info.size)
    try:
        model.load_state_dict(ckpt["model"])
    except (RuntimeError, KeyError, TypeError, AttributeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise FarsightError(
            f"{ckpt_path}: its weights do not fit model {info.model} as config.json describes it: "
            f"{first[:200]}"
        ) from None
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
