"""Checkpoints that hold data only: tensors, numbers, strings, lists and dicts.

They are read with `torch.load(..., weights_only=True)`, so a downloaded run's checkpoint.pt can
never run code when it is evaluated or resumed (a pickle may name any callable; `weights_only`
refuses all but tensors and plain containers). A file that is not a plain checkpoint is refused with
one line naming it. Checkpoints written before the format was recorded are refused too (they were
read with full pickle); one that you trust is converted in place by

    python -m farsight_data.models.checkpoint --trust RUN/checkpoint.pt
"""

from __future__ import annotations

import argparse
import pickle
import sys
import zipfile
from pathlib import Path
from typing import Any

from ..errors import FarsightError
from ..fileio import atomic_path

CHECKPOINT_FORMAT = "farsight-checkpoint/1"
CONVERT_COMMAND = "python -m farsight_data.models.checkpoint --trust {path}"
_KEYS = ("step", "model", "optimizers", "torch_rng")


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Write `state` (plain types and tensors only) with the format marker, atomically."""
    import torch

    with atomic_path(Path(path)) as tmp:
        torch.save({"format": CHECKPOINT_FORMAT, **state}, tmp)


def load_checkpoint(path: Path, map_location="cpu") -> dict[str, Any]:
    """A checkpoint's contents, read without running anything in it."""
    import torch

    path = Path(path)
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, zipfile.BadZipFile, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise FarsightError(
            f"{path}: not a plain checkpoint (it holds more than tensors and plain data, or is "
            f"corrupt; it was not loaded): {first[:200]}"
        ) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise FarsightError(
            f"{path}: a checkpoint without the format {CHECKPOINT_FORMAT!r} (written by an older "
            f"version, or not ours); if you trust where it came from, convert it: "
            + CONVERT_COMMAND.format(path=path)
        )
    missing = [k for k in _KEYS if k not in ckpt]
    if missing:
        raise FarsightError(f"{path}: checkpoint lacks {', '.join(missing)}")
    return ckpt


def convert_trusted(path: Path) -> None:
    """Rewrite an older checkpoint in the plain format. Reads it with full pickle: trusted files only."""
    import torch

    path = Path(path)
    ckpt = torch.load(path, map_location="cpu", weights_only=False)  # the user vouched for this file
    if not isinstance(ckpt, dict) or not all(k in ckpt for k in _KEYS):
        raise FarsightError(f"{path}: not a farsight checkpoint (no {', '.join(_KEYS)})")
    state = {k: v for k, v in ckpt.items() if k != "format"}
    rng = state["torch_rng"]
    state["torch_rng"] = rng if isinstance(rng, torch.Tensor) else torch.as_tensor(rng, dtype=torch.uint8)
    save_checkpoint(path, state)
    load_checkpoint(path)  # what was written loads with weights_only


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m farsight_data.models.checkpoint",
        description="Convert a trusted older checkpoint.pt to the plain format (loads it with full pickle).",
    )
    parser.add_argument("--trust", type=Path, required=True, metavar="CHECKPOINT", help="the file to convert")
    args = parser.parse_args(argv)
    try:
        convert_trusted(args.trust)
    except FarsightError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"converted {args.trust} to {CHECKPOINT_FORMAT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
