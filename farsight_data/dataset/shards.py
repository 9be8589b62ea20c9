"""WebDataset shards: sample encoding, deterministic tar writing and a plain-numpy reader.

A sample keyed `<city>-<from>-<to>-<frame:05d>` has members `<key>.rgb.png` (uint8 RGB),
`<key>.depth.exr` (float32 channel `Y`, metres, ZIP; see exr.py), `<key>.sem.png` (uint8 class ids),
optionally `<key>.range.exr`, and `<key>.json` (camera and provenance, and `depth_channel`). Tars are
written with a fixed mtime and owner so the same frames give the same bytes.

`wds_decode` is the handler that makes `webdataset.WebDataset(urls).decode(wds_decode)` yield
float32 metres, uint8 class ids, uint8 RGB and the json as a dict.
"""

from __future__ import annotations

import io
import json
import tarfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FarsightError
from ..fileio import read_json
from ..untrusted import (
    array,
    check_regular_file,
    check_tar_member,
    integer,
    matrix,
    open_image,
    parse_json,
    resolve_inside,
    table,
    text,
)
from .exr import DEPTH_CHANNEL, LEGACY_DEPTH_CHANNEL, decode_depth_exr, encode_depth_exr

DATASET_FORMAT = "farsight-dataset/1"
SHARD_MTIME = 0  # fixed tar member time: reproducible bytes
FORBIDDEN_IN_KEYS = "./\\ "
# zlib level 1 with the run-length strategy, through libpng (OpenCV): on rendered 640x480 frames of
# the varied highrise city 18 ms and 364 kB a frame, against Pillow's 30 ms and 393 kB at its level 1 and
# 125 ms and 352 kB at its default 6 (docs/benchmarks.md); encoding at level 6 cost more than
# rendering the frame. Lossless either way: the pixels decode the same
PNG_COMPRESS_LEVEL = 1


def check_key_part(value: str, what: str) -> None:
    """WebDataset splits member names at the first dot, so keys must not contain one."""
    bad = [c for c in FORBIDDEN_IN_KEYS if c in value]
    if not value or bad:
        raise FarsightError(f"{what} {value!r} cannot be used in sample keys (no dots, slashes or spaces)")


def sample_key(city: str, trajectory: str, frame: int) -> str:
    return f"{city}-{trajectory}-{frame:05d}"


def shard_name(city: str, trajectory: str, index: int) -> str:
    return f"{city}-{trajectory}-{index:05d}.tar"


def _png(array: np.ndarray) -> bytes:
    """PNG bytes of an (H, W, 3) uint8 RGB or (H, W) uint8 image."""
    import cv2

    image = array[..., ::-1] if array.ndim == 3 else array  # OpenCV writes BGR
    params = [
        cv2.IMWRITE_PNG_COMPRESSION,
        PNG_COMPRESS_LEVEL,
        cv2.IMWRITE_PNG_STRATEGY,
        cv2.IMWRITE_PNG_STRATEGY_RLE,
    ]
    ok, data = cv2.imencode(".png", np.ascontiguousarray(image), params)
    if not ok:
        raise FarsightError(f"PNG encoding failed for an image of shape {array.shape}")
    return data.tobytes()


def encode_sample(
    rgb: np.ndarray,
    depth_m: np.ndarray,
    semantics: np.ndarray,
    meta: dict[str, Any],
    range_m: np.ndarray | None = None,
) -> dict[str, bytes]:
    """Tar member payloads (extension -> bytes) of one sample; depth, range and the json must be
    finite (a NaN pose or depth is a failed render, never a published sample)."""
    for name, values in (("depth", depth_m), ("range", range_m)):
        if values is not None and not np.isfinite(values).all():
            raise FarsightError(f"sample {meta.get('key', '?')}: its {name} is not finite everywhere")
    try:
        text = json.dumps({**meta, "depth_channel": DEPTH_CHANNEL}, sort_keys=True, allow_nan=False)
    except ValueError:
        raise FarsightError(f"sample {meta.get('key', '?')}: its pose or camera is not finite") from None
    members = {
        "rgb.png": _png(np.ascontiguousarray(rgb, dtype=np.uint8)),
        "depth.exr": encode_depth_exr(depth_m),
        "sem.png": _png(np.ascontiguousarray(semantics, dtype=np.uint8)),
        "json": text.encode(),
    }
    if range_m is not None:
        members["range.exr"] = encode_depth_exr(range_m)
    return members


def shard_bytes(samples: list[tuple[str, dict[str, bytes]]]) -> bytes:
    """One WebDataset tar of (key, members) samples, as bytes.

    Members are `<key>.<extension>` in sorted extension order, as webdataset's TarWriter writes them;
    we write with tarfile directly because importing webdataset imports torch (1.5 s, ~200 MB) in a
    stage that does not need it. Tests read these shards back with webdataset itself.
    """
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.GNU_FORMAT) as tar:
        for key, members in samples:
            for ext in sorted(members):
                data = members[ext]
                info = tarfile.TarInfo(f"{key}.{ext}")
                info.size, info.mtime, info.mode = len(data), SHARD_MTIME, 0o444
                info.uname = info.gname = "farsight"
                tar.addfile(info, io.BytesIO(data))
    return buf.getvalue()


@dataclass
class Sample:
    key: str
    rgb: np.ndarray
    """(H, W, 3) uint8"""
    depth_m: np.ndarray
    """(H, W) float32 z-depth, metres, 0 = no surface"""
    semantics: np.ndarray
    """(H, W) uint8 class ids"""
    meta: dict[str, Any]
    range_m: np.ndarray | None = None

    @property
    def K(self) -> np.ndarray:
        return np.asarray(self.meta["K"], dtype=np.float64)

    @property
    def cam_to_world(self) -> np.ndarray:
        return np.asarray(self.meta["cam_to_world"], dtype=np.float64)


def decode_sample(key: str, members: dict[str, bytes]) -> Sample:
    """A sample from its tar members, checked: every member there, RGB three channels and labels
    one, all of one size, depth finite and >= 0, K and cam_to_world finite matrices."""
    where = f"sample {key}"
    missing = [m for m in ("rgb.png", "depth.exr", "sem.png", "json") if m not in members]
    if missing:
        raise FarsightError(f"{where}: no {', '.join(missing)} in its shard")

    def png(name: str, mode: str) -> np.ndarray:
        with open_image(members[name], f"{where}: {name}") as im:
            if im.mode != mode:
                raise FarsightError(f"{where}: {name} is {im.mode}, not {mode}")
            try:
                return np.array(im)
            except OSError as exc:  # truncated pixel data
                raise FarsightError(f"{where}: {name} is not a readable PNG ({exc})") from None

    meta = table(parse_json(members["json"], f"{where}: json"), f"{where}: json")
    matrix(meta.get("K"), 3, 3, f"{where}: json field 'K'")
    matrix(meta.get("cam_to_world"), 4, 4, f"{where}: json field 'cam_to_world'")
    # samples written before the json named the channel have `Z`
    channel = meta.get("depth_channel", LEGACY_DEPTH_CHANNEL)
    if not isinstance(channel, str):
        raise FarsightError(f"{where}: json field 'depth_channel' must be a channel name")
    sample = Sample(
        key=key,
        rgb=png("rgb.png", "RGB"),
        depth_m=decode_depth_exr(members["depth.exr"], channel),
        semantics=png("sem.png", "L"),
        meta=meta,
        range_m=decode_depth_exr(members["range.exr"], channel) if "range.exr" in members else None,
    )
    shape = sample.rgb.shape[:2]
    for name, values in (("depth", sample.depth_m), ("labels", sample.semantics), ("range", sample.range_m)):
        if values is not None and values.shape != shape:
            raise FarsightError(
                f"{where}: its {name} is {values.shape[1]}x{values.shape[0]}, the RGB {shape[1]}x{shape[0]}"
            )
    for name, values in (("depth", sample.depth_m), ("range", sample.range_m)):
        if values is not None and not (np.isfinite(values).all() and (values >= 0).all()):
            raise FarsightError(f"{where}: its {name} holds values that are negative or not finite")
    return sample


def wds_decode(key: str, data: bytes) -> Any:
    """A webdataset decoder handler for our members; None for any other key (the next handler's).

        dataset = webdataset.WebDataset(urls).decode(wds_decode)

    gives `depth.exr` and `range.exr` as (H, W) float32 metres (0 = no surface), `sem.png` as
    (H, W) uint8 class ids, `rgb.png` as (H, W, 3) uint8 and `json` as a dict. It is a plain
    module-level function, so it pickles into DataLoader worker processes.
    """
    name = "." + key.lower().lstrip(".")  # webdataset passes ".depth.exr"; accept "depth.exr" too
    if name.endswith((".depth.exr", ".range.exr")):
        return decode_depth_exr(data)
    if name.endswith(".sem.png"):
        with open_image(data, name) as im:
            return np.array(im, dtype=np.uint8)
    if name.endswith(".rgb.png"):
        with open_image(data, name) as im:
            return np.array(im.convert("RGB"), dtype=np.uint8)
    if name.endswith(".json"):
        return parse_json(data, name)
    return None


def read_shard_members(path: Path) -> Iterator[tuple[str, dict[str, bytes]]]:
    """(key, {extension: bytes}) per sample, in tar order."""
    size = check_regular_file(path, "shard")
    try:
        yield from _shard_members(path, size)
    except tarfile.TarError as exc:  # a truncated or lying header, past what check_tar_member sees
        raise FarsightError(f"shard {path}: not a readable tar ({exc})") from None


def _shard_members(path: Path, size: int) -> Iterator[tuple[str, dict[str, bytes]]]:
    current, members = None, {}
    with tarfile.open(path, "r") as tar:
        for info in tar:
            if not info.isfile():
                continue
            check_tar_member(info, path, size)
            name = info.name.rsplit("/", 1)[-1]
            key, _, ext = name.partition(".")
            if current is not None and key != current:
                yield current, members
                members = {}
            current = key
            data = tar.extractfile(info).read()
            if len(data) != info.size:
                raise FarsightError(f"shard {path}: member {info.name} is cut short")
            members[ext] = data
    if current is not None:
        yield current, members


@dataclass
class DatasetReader:
    """Iterate a finished dataset directory's samples, or fetch one by key (plain numpy, no torch)."""

    directory: Path
    info: dict[str, Any] = field(init=False)
    _index: dict[str, Path] | None = field(init=False, default=None)
    _shard_paths: list[Path] = field(init=False, default_factory=list)

    def __post_init__(self) -> None:
        self.directory = Path(self.directory)
        path = self.directory / "dataset.json"
        if not path.exists():
            if (self.directory / "progress.json").exists():
                raise FarsightError(
                    f"{self.directory} is an unfinished dataset (no dataset.json); rerun to resume it"
                )
            raise FarsightError(f"{self.directory} is not a dataset: dataset.json is missing")
        self.info = table(read_json(path, "dataset"), str(path))
        if self.info.get("format") != DATASET_FORMAT:
            raise FarsightError(f"{path}: format must be {DATASET_FORMAT!r}")
        shards = array(self.info.get("shards", []), f"{path}: field 'shards'")
        for i, s in enumerate(shards):
            table(s, f"{path}: shards[{i}]")
            integer(s.get("samples"), f"{path}: shards[{i}].samples", 0, 10_000_000)
        self._shard_paths = [
            resolve_inside(
                self.directory, text(s.get("file"), f"{path}: shards[{i}].file"), f"{path}: shards[{i}].file"
            )
            for i, s in enumerate(shards)
        ]

    @property
    def shard_paths(self) -> list[Path]:
        return list(self._shard_paths)

    def __len__(self) -> int:
        return int(sum(s["samples"] for s in self.info["shards"]))

    def __iter__(self) -> Iterator[Sample]:
        for path in self.shard_paths:
            for key, members in read_shard_members(path):
                yield decode_sample(key, members)

    def keys(self) -> list[str]:
        return list(self._build_index())

    def _build_index(self) -> dict[str, Path]:
        if self._index is None:
            index = {}
            for path in self.shard_paths:
                check_regular_file(path, "shard")
                try:
                    with tarfile.open(path, "r") as tar:
                        for info in tar:
                            key = info.name.rsplit("/", 1)[-1].partition(".")[0]
                            index.setdefault(key, path)
                except tarfile.TarError as exc:
                    raise FarsightError(f"shard {path}: not a readable tar ({exc})") from None
            self._index = index
        return self._index

    def get(self, key: str) -> Sample:
        index = self._build_index()
        if key not in index:
            raise KeyError(f"no sample {key!r} in {self.directory}")
        members = {}
        for k, sample_members in read_shard_members(index[key]):
            if k == key:
                members.update(sample_members)
        return decode_sample(key, members)
