"""Training data: samples of one or more dataset directories, split, resized, augmented, as tensors.

Splits: `random:F` (a fraction F of the frames for training, chosen with the run's seed; the paper's
540 / 360 of 900 is random:0.6), `city:NAME` (train on every other city, test on NAME), `keys:FILE`
(the training keys, one per line; the rest is the test set), `all` (everything trains).
Depth is resized with nearest-neighbour sampling (an average of two surfaces is no surface's depth)
and RGB bilinearly; horizontal flips are drawn per (seed, epoch, sample), so resumed runs see the same.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..dataset.shards import DatasetReader, decode_sample, read_shard_members
from ..errors import FarsightError
from ..render.camera import camera_channels


@dataclass(frozen=True)
class Split:
    train: tuple[str, ...]
    test: tuple[str, ...]


def parse_split(spec: str, keys_by_city: dict[str, list[str]], seed: int) -> Split:
    keys = sorted(k for ks in keys_by_city.values() for k in ks)
    kind, _, arg = spec.partition(":")
    if kind == "all":
        return Split(tuple(keys), ())
    if kind == "random":
        try:
            frac = float(arg)
        except ValueError:
            raise FarsightError(f"split {spec!r}: give random:FRACTION, e.g. random:0.6") from None
        if not 0 < frac < 1:
            raise FarsightError(f"split {spec!r}: the fraction must be in (0, 1)")
        order = np.random.default_rng(seed).permutation(len(keys))
        n = int(round(frac * len(keys)))
        train = sorted(keys[i] for i in order[:n])
        test = sorted(keys[i] for i in order[n:])
        return Split(tuple(train), tuple(test))
    if kind == "city":
        if arg not in keys_by_city:
            raise FarsightError(
                f"split {spec!r}: no city {arg!r} in the data (cities: {', '.join(keys_by_city)})"
            )
        test = sorted(keys_by_city[arg])
        return Split(tuple(k for k in keys if k not in set(test)), tuple(test))
    if kind == "keys":
        path = Path(arg)
        if not path.is_file():
            raise FarsightError(f"split {spec!r}: key file {path} does not exist")
        wanted = {line.strip() for line in path.read_text().splitlines() if line.strip()}
        unknown = sorted(wanted - set(keys))
        if unknown:
            raise FarsightError(f"split {spec!r}: {len(unknown)} keys are not in the data, e.g. {unknown[0]}")
        return Split(tuple(sorted(wanted)), tuple(k for k in keys if k not in wanted))
    raise FarsightError(f"unknown split {spec!r}; use random:F, city:NAME, keys:FILE or all")


def _flip_draw(seed: int, epoch: int, key: str) -> bool:
    return (zlib.crc32(f"{seed}:{epoch}:{key}".encode()) & 1) == 1


class DepthFrames(torch.utils.data.Dataset):
    """Frames of dataset directories as tensors at `size` (width, height); decoded once, kept in memory.

    Item: rgb (3, H, W) in [0, 1], depth (1, H, W) metres, valid (1, H, W) bool, semantics (H, W)
    int64, K and cam_to_world; with `camera`, also camera (2, H, W) (render.camera.camera_channels, made per
    access and flipped with the image).
    """

    def __init__(
        self,
        directories: list[Path],
        keys: tuple[str, ...] | None,
        size: tuple[int, int],
        augment: bool = False,
        seed: int = 0,
        camera: bool = False,
    ) -> None:
        self.size, self.augment, self.seed, self.epoch = size, augment, seed, 0
        self.camera = camera
        self.readers = [DatasetReader(d) for d in directories]
        wanted = None if keys is None else set(keys)
        self.items: list[dict[str, torch.Tensor | str]] = []
        for reader in self.readers:
            for path in reader.shard_paths:
                for key, members in read_shard_members(path):
                    if wanted is None or key in wanted:
                        self.items.append(self._prepare(decode_sample(key, members)))
        self.items.sort(key=lambda it: it["key"])
        if not self.items:
            raise FarsightError("the split has no frames")

    def _prepare(self, s) -> dict:
        w, h = self.size
        rgb = torch.from_numpy(np.ascontiguousarray(s.rgb)).permute(2, 0, 1).float()[None] / 255.0
        depth = torch.from_numpy(np.ascontiguousarray(s.depth_m))[None, None]
        sem = torch.from_numpy(s.semantics.astype(np.int64))[None, None].float()
        if (rgb.shape[-1], rgb.shape[-2]) != (w, h):
            rgb = F.interpolate(rgb, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
            depth = F.interpolate(depth, size=(h, w), mode="nearest")
            sem = F.interpolate(sem, size=(h, w), mode="nearest")
        depth = depth[0]
        K = torch.tensor(s.meta["K"], dtype=torch.float64)
        K[0] *= w / s.rgb.shape[1]  # continuous pixel coordinates scale with the image:
        K[1] *= h / s.rgb.shape[0]  # K becomes diag(sx, sy, 1) K
        return {
            "key": s.key,
            "city": s.meta.get("city", ""),
            "rgb": rgb[0].clamp(0, 1),
            "depth": depth,
            "valid": depth > 0,
            "semantics": sem[0, 0].long(),
            "K": K,
            "cam_to_world": torch.tensor(s.meta["cam_to_world"], dtype=torch.float64),
        }

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        item = self.items[i]
        if self.camera:
            K, pose = item["K"].numpy(), item["cam_to_world"].numpy()
            item = {**item, "camera": torch.from_numpy(camera_channels(K, pose, *self.size))}
        if self.augment and _flip_draw(self.seed, self.epoch, item["key"]):
            item = {
                k: (
                    v.flip(-1)
                    if isinstance(v, torch.Tensor) and v.ndim >= 2 and k not in ("K", "cam_to_world")
                    else v
                )
                for k, v in item.items()
            }
        return item


def keys_by_city(directories: list[Path]) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for d in directories:
        reader = DatasetReader(d)
        city = reader.info.get("city", Path(d).name)
        out.setdefault(city, []).extend(reader.keys())
    return out
