"""A torch IterableDataset over a dataset directory's shards (torch is imported only here).

Shards are split across DataLoader workers (and, with `rank`/`world_size`, across processes), so
each sample is read exactly once per epoch. Depth 0 (sky, holes) is kept as 0; trainers mask it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from .shards import DatasetReader, Sample, decode_sample, read_shard_members

try:
    import torch
    from torch.utils.data import IterableDataset, get_worker_info
except ImportError as exc:  # pragma: no cover - torch is a pinned dependency of `make setup`
    raise ImportError(
        "farsight_data.dataset.torch_data needs torch: pip install 'farsight-data[torch]'"
    ) from exc


def sample_to_tensors(sample: Sample) -> dict[str, Any]:
    """rgb (3, H, W) float32 in [0, 1], depth (1, H, W) metres, semantics (H, W) int64, valid mask."""
    depth = torch.from_numpy(np.ascontiguousarray(sample.depth_m))[None]
    return {
        "key": sample.key,
        "rgb": torch.from_numpy(np.ascontiguousarray(sample.rgb)).permute(2, 0, 1).float() / 255.0,
        "depth": depth,
        "valid": depth > 0,
        "semantics": torch.from_numpy(sample.semantics.astype(np.int64)),
        "K": torch.tensor(sample.meta["K"], dtype=torch.float64),
        "cam_to_world": torch.tensor(sample.meta["cam_to_world"], dtype=torch.float64),
    }


class ShardDataset(IterableDataset):
    """Iterate samples of `directory` (optionally only `keys`), as tensors or via `transform`."""

    def __init__(
        self,
        directory: Path,
        keys: set[str] | None = None,
        transform: Callable[[Sample], Any] = sample_to_tensors,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        self.reader = DatasetReader(directory)
        self.keys = None if keys is None else set(keys)
        self.transform = transform
        self.rank, self.world_size = rank, world_size

    def _my_shards(self) -> list[Path]:
        shards = self.reader.shard_paths[self.rank :: self.world_size]
        info = get_worker_info()
        if info is not None:
            shards = shards[info.id :: info.num_workers]
        return shards

    def __iter__(self) -> Iterator[Any]:
        for path in self._my_shards():
            for key, members in read_shard_members(path):
                if self.keys is None or key in self.keys:
                    yield self.transform(decode_sample(key, members))
