"""`farsight train`: the one training loop. Any registered model, any dataset directories, resumable.

A run directory holds config.json (everything the run depends on), checkpoint.pt (model, optimiser
and RNG state, written atomically every `checkpoint_every` steps and at the end; tensors and plain
data only, read with weights_only: checkpoint.py) and log.jsonl (one
line per step: step, epoch, each loss term, samples/s). The data order is a permutation per epoch
drawn from (seed, epoch), so a resumed run continues exactly where the stopped one was.

Under torchrun (or `farsight train --nproc K`) the same loop runs data-parallel (see distributed.py):
every process draws the same global batch and takes its share; process 0 writes the run directory.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..config import to_dict
from ..errors import FarsightError
from ..fileio import atomic_path, machine_info, package_versions, write_json_atomic
from ..models.checkpoint import load_checkpoint, save_checkpoint
from ..untrusted import read_text

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    model: str
    """registered model name (farsight train --list)"""
    model_config: dict[str, Any] = field(default_factory=dict)
    """the model's own config fields (unknown keys are rejected by the model's config)"""
    split: str = "random:0.6"
    """random:F, city:NAME, keys:FILE or all"""
    width: int | None = None
    height: int | None = None
    """None (both): the model's native size (farsight train --list)"""
    batch_size: int = 4
    max_steps: int | None = None
    epochs: int = 1
    lr: float | None = None
    """None: the model's own default"""
    seed: int = 0
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """where to train: cuda when torch sees a GPU (auto), else the CPU; cuda without one is an error"""
    checkpoint_every: int = 100
    augment: bool = True
    """horizontal flips"""
    stages: tuple[str, ...] = ()
    """models trained stage-wise (mae-full, rgb2sd): the stages in order, each for max_steps (or
    epochs); each stage's weights are kept in stages/<stage>.pt. Empty: one stage."""

    def __post_init__(self) -> None:
        if self.batch_size < 1 or (self.max_steps is not None and self.max_steps < 1) or self.epochs < 1:
            raise FarsightError(
                f"batch_size, max_steps and epochs must be >= 1, got {self.batch_size}, "
                f"{self.max_steps} and {self.epochs}"
            )
        if self.lr is not None and not 0 < self.lr < 1e3:
            raise FarsightError(f"lr must be > 0 (and finite), got {self.lr}")
        if self.checkpoint_every < 1:
            raise FarsightError(f"checkpoint_every must be >= 1, got {self.checkpoint_every}")


@dataclass(frozen=True)
class TrainSummary:
    """What a training run did."""

    model: str
    out_dir: Path
    steps: int
    """optimiser steps the run holds now"""
    trained_steps: int
    """of those, the ones this call took (a resumed run took the rest before)"""
    seconds: float
    train_frames: int
    test_frames: int
    processes: int = 1
    rank: int = 0
    """this process's rank in a data-parallel run (0: the one that reports)"""

    def lines(self) -> list[str]:
        on = f" in {self.processes} processes" if self.processes > 1 else ""
        return [
            f"trained {self.model}: step {self.steps} ({self.trained_steps} now, {self.seconds:.1f} s{on}) "
            f"on {self.train_frames} frames -> {self.out_dir}"
        ]


def _device(name: str):
    import torch

    if name == "cuda" and not torch.cuda.is_available():
        raise FarsightError.about("device", "device cuda: torch sees no CUDA GPU here (is it the CPU build?)")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _batches(n: int, batch_size: int, seed: int, epoch: int) -> list[np.ndarray]:
    order = np.random.default_rng([seed, epoch]).permutation(n)
    return [order[i : i + batch_size] for i in range(0, n - batch_size + 1, batch_size)] or [order]


def train(
    data_dirs: list[Path],
    out_dir: Path,
    config: TrainConfig,
    resume: bool = False,
    progress: bool | None = None,
) -> TrainSummary:
    """Train `config.model` on the training split of `data_dirs`."""
    import torch

    from .. import models
    from . import distributed
    from .data import DepthFrames, keys_by_city, parse_split

    out_dir = Path(out_dir)
    size = models.resolve_size(config.model, config.width, config.height)  # unknown model fails here
    ckpt_path = out_dir / "checkpoint.pt"
    if resume:
        if not (out_dir / "config.json").exists():
            raise FarsightError(f"--resume: {out_dir} is not a run (no config.json)")
        previous = models.read_run_info(out_dir).train
        if previous["model"] != config.model:
            raise FarsightError(
                f"--resume: {out_dir} is a run of model {previous['model']!r}, not {config.model!r}"
            )
        # how long to train may change on resume (to extend a run); nothing else may
        extendable = {"max_steps", "epochs", "checkpoint_every"}
        changed = sorted(k for k in previous if k not in extendable and previous[k] != to_dict(config).get(k))
        if changed:
            raise FarsightError(f"--resume: settings differ from the run's ({', '.join(changed)})")
    elif out_dir.exists() and any(out_dir.iterdir()):
        raise FarsightError(
            f"{out_dir} exists and is not empty; use --resume to continue it, or another --out"
        )
    cities = keys_by_city(data_dirs)
    split = parse_split(config.split, cities, config.seed)
    if not split.train:
        raise FarsightError(f"split {config.split!r} leaves no training frames")
    device = _device(config.device)
    ctx = distributed.from_environment(device.type == "cuda")
    distributed.check_batch(config.batch_size, ctx)
    if ctx.enabled and device.type == "cuda":
        device = torch.device("cuda", ctx.local_rank)
    torch.manual_seed(config.seed)
    model = models.build(config.model, config.model_config, size, config.lr)
    model.set_seed(config.seed)
    if ctx.enabled and device.type == "cuda":
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    model = model.to(device)
    data = DepthFrames(
        data_dirs,
        split.train,
        size,
        augment=config.augment,
        seed=config.seed,
        camera=getattr(model, "needs_camera", False),
    )
    steps_per_epoch = len(_batches(len(data), config.batch_size, config.seed, 0))
    per_stage = config.max_steps if config.max_steps is not None else config.epochs * steps_per_epoch
    stages = tuple(config.stages) or (None,)
    for st in stages:
        if st is not None:
            model.set_stage(st)  # fails with the model's stages listed before any training
    total = per_stage * len(stages)
    step = 0
    if resume and ckpt_path.exists():
        ckpt = load_checkpoint(ckpt_path, map_location=device)
        model.load_state_dict(ckpt["model"])
        model.load_optimizer_state(ckpt["optimizers"])
        torch.set_rng_state(ckpt["torch_rng"].cpu())
        if "model_rng" in ckpt:
            model.rng.set_state(ckpt["model_rng"].cpu())
        if ckpt.get("stage"):
            model.set_stage(ckpt["stage"])
        step = int(ckpt["step"])
        if ctx.is_main:
            _truncate_log(out_dir / "log.jsonl", step)
    if ctx.enabled:
        distributed.broadcast_state(model)
        model.gradient_sync = lambda params: distributed.average_gradients(params, ctx.world_size)
    if ctx.is_main:
        _write_run_files(out_dir, config, data_dirs, split, size, device, ctx)
    summary = _loop(
        model,
        data,
        config,
        size,
        stages,
        per_stage,
        total,
        step,
        steps_per_epoch,
        out_dir,
        device,
        ctx,
        progress,
    )
    distributed.barrier_and_leave(ctx)
    return TrainSummary(
        config.model,
        out_dir,
        **summary,
        train_frames=len(split.train),
        test_frames=len(split.test),
        processes=ctx.world_size,
        rank=ctx.rank,
    )


def _write_run_files(out_dir, config, data_dirs, split, size, device, ctx) -> None:
    import torch

    from .. import models

    out_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(
        out_dir / "config.json",
        {
            "train": to_dict(config),
            "data": [str(Path(d).resolve()) for d in data_dirs],
            "split": {"train": len(split.train), "test": len(split.test)},
            "size": list(size),
            "model_config": to_dict(models.config_class(config.model)(**config.model_config)),
            "versions": package_versions(),
            "device": str(device),
            # CPU torch picks its kernels by the CPU (AVX2, AVX-512, ...), so the same data and
            # seed may train to other weights on another CPU: a run says which it had
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "machine": machine_info(),
            "processes": ctx.world_size,
        },
    )
    (out_dir / "split.json").write_text(
        json.dumps({"train": list(split.train), "test": list(split.test)}) + "\n"
    )


def _loop(
    model, data, config, size, stages, per_stage, total, step, steps_per_epoch, out_dir, device, ctx, progress
):
    """Train from `step` to `total`; only process 0 writes (log, stage weights, checkpoints)."""
    import contextlib

    import torch
    from tqdm import tqdm

    from . import distributed

    ckpt_path = out_dir / "checkpoint.pt"

    def save() -> None:
        save_checkpoint(
            ckpt_path,
            {
                "step": step,
                "model": model.state_dict(),
                "optimizers": model.optimizer_state(),
                "torch_rng": torch.get_rng_state(),
                "model_rng": model.rng.get_state(),
                "model_name": config.model,
                "size": list(size),
            },
        )

    bar = tqdm(
        total=total,
        initial=step,
        unit="step",
        desc=f"train {config.model}",
        disable=progress is False or not ctx.is_main or None,
    )
    t0 = time.perf_counter()
    start = step
    logging_here = open(out_dir / "log.jsonl", "a") if ctx.is_main else contextlib.nullcontext()
    with logging_here as logf:
        while step < total:
            stage = stages[step // per_stage]
            if stage is not None and model.stage != stage:
                model.set_stage(stage)
            epoch, pos = divmod(step, steps_per_epoch)
            data.epoch = epoch
            idx = _batches(len(data), config.batch_size, config.seed, epoch)[pos]
            items = [data[int(i)] for i in idx[ctx.rank :: ctx.world_size]]
            batch = {
                k: torch.stack([it[k] for it in items]).to(device)
                for k in ("rgb", "depth", "valid", "semantics") + (("camera",) if data.camera else ())
            }
            t_step = time.perf_counter()
            terms = model.train_step(batch)
            if ctx.enabled:
                terms = distributed.average_terms(terms, ctx.world_size)
            step += 1
            rate = len(idx) / max(time.perf_counter() - t_step, 1e-9)
            entry = {
                "step": step,
                "epoch": epoch,
                **({"stage": stage} if stage else {}),
                **terms,
                "samples_per_s": rate,
            }
            bar.update(1)
            bar.set_postfix(loss=f"{terms['loss']:.4f}")
            if not ctx.is_main:
                continue
            logf.write(json.dumps(entry) + "\n")
            logf.flush()
            if stage is not None and step % per_stage == 0:
                (out_dir / "stages").mkdir(exist_ok=True)
                with atomic_path(out_dir / "stages" / f"{stage}.pt") as tmp:
                    torch.save(model.state_dict(), tmp)
            if step % config.checkpoint_every == 0 or step == total:
                save()
    bar.close()
    return {"steps": step, "trained_steps": step - start, "seconds": time.perf_counter() - t0}


def _truncate_log(path: Path, step: int) -> None:
    """Keep the log lines of the steps the checkpoint contains (a stop may have logged a few more)."""
    if not path.exists():
        return
    lines = [ln for ln in read_text(path, "training log").splitlines() if _logged_step(ln) <= step]
    path.write_text("".join(ln + "\n" for ln in lines))


def _logged_step(line: str) -> float:
    """The step of one log line; a line that is not one (cut short by a kill, edited) is dropped as
    if after every step."""
    try:
        entry = json.loads(line)
    except (ValueError, RecursionError):
        return math.inf
    step = entry.get("step") if isinstance(entry, dict) else None
    return step if isinstance(step, int) and not isinstance(step, bool) else math.inf


def read_log(run_dir: Path) -> list[dict[str, Any]]:
    return [json.loads(ln) for ln in (Path(run_dir) / "log.jsonl").read_text().splitlines() if ln.strip()]
