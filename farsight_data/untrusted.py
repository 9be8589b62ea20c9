"""Reading files that came from elsewhere: names stay inside their folder, reads are bounded, nothing
is fetched from the network, and nothing in a file is run.

Datasets, runs, cities, tilesets and recipes are made to be shared, so every name read out of one
(a shard in dataset.json, a texture in a glTF, a frame in a seeds file, a content URI in a
tileset) is checked here before it becomes a path, and every size a header claims is checked
against the bytes that are really there before anything is allocated for it.
"""

from __future__ import annotations

import json
import os
import stat
import struct
import warnings
from pathlib import Path, PurePosixPath

from .errors import FarsightError

MAX_IMAGE_PIXELS = 120_000_000
"""largest image (PNG, JPEG, EXR) decoded: above any camera's frames (100 MP medium format), far
below what a decompression bomb claims; 1.4 GB as float32 RGB, the bound on one decode"""
MAX_DATA_URI_BYTES = 8 << 20
"""largest embedded `data:` buffer accepted in a glTF (small embedded buffers are legitimate)"""
MAX_TEXT_BYTES = 256 << 20
"""largest JSON or TOML document read whole (a tileset, an Earth Studio export of hours, a recipe)"""
GLB_MAGIC = b"glTF"
_SCHEMES = ("http:", "https:", "ftp:", "file:", "s3:", "gs:")


def check_relative_name(name: str, what: str) -> PurePosixPath:
    """A relative name that stays inside its folder: no absolute path, no `..`, no URL or drive."""
    if not isinstance(name, str) or not name.strip():
        raise FarsightError(f"{what}: expected a file name, got {name!r}")
    if "\x00" in name or any(len(part) > 255 for part in name.split("/")):
        raise FarsightError(f"{what}: {name[:80]!r} has a NUL byte or a name over 255 characters")
    lowered = name.strip().lower()
    if "://" in lowered or lowered.startswith(_SCHEMES) or lowered.startswith("data:"):
        raise FarsightError(f"{what}: {name!r} is a URL; only local files inside the folder are read")
    if "\\" in name or (len(name) > 1 and name[1] == ":"):
        raise FarsightError(f"{what}: {name!r} is not a relative POSIX path")
    pure = PurePosixPath(name)
    if pure.is_absolute() or ".." in pure.parts:
        raise FarsightError(f"{what}: {name!r} leads outside its folder (absolute or '..')")
    return pure


def check_regular_file(path: Path, what: str) -> int:
    """The size of `path`, refused unless it is a regular file (a FIFO would block its reader
    forever, a device never ends, a directory is not a document); symlinks are followed."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise FarsightError(f"{what}: {path} does not exist") from None
    except (OSError, ValueError) as exc:  # a NUL byte, a name over 255 characters, no permission
        raise FarsightError(f"{what}: cannot open {str(path)[:200]!r} ({exc})") from None
    if stat.S_ISDIR(st.st_mode):
        raise FarsightError(f"{what}: {path} is a directory, not a file")
    if not stat.S_ISREG(st.st_mode):
        raise FarsightError(f"{what}: {path} is not a regular file (a pipe, socket or device)")
    return st.st_size


def read_text(path: Path, what: str, max_bytes: int = MAX_TEXT_BYTES) -> str:
    """A whole text document from a regular file of at most `max_bytes`, as UTF-8."""
    size = check_regular_file(path, what)
    if size > max_bytes:
        raise FarsightError(
            f"{what}: {path} is {size / 1e6:.0f} MB, over the {max_bytes / 1e6:.0f} MB read whole"
        )
    try:
        return Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise FarsightError(f"{what}: {path} is not UTF-8 text ({exc})") from None
    except OSError as exc:
        raise FarsightError(f"{what}: cannot read {path} ({exc})") from None


def _no_constant(name: str):
    raise ValueError(f"{name} is not a number JSON allows")


def parse_json(text: str | bytes, what: str):
    """JSON as data, strictly: NaN and Infinity (Python's extensions) refused, nesting bounded by
    the parser's recursion (a document nested 100000 deep is one error, not a RecursionError)."""
    try:
        return json.loads(text, parse_constant=_no_constant)
    except RecursionError:
        raise FarsightError(f"{what}: nested too deeply to be a document of ours") from None
    except (json.JSONDecodeError, UnicodeDecodeError, ValueError) as exc:
        raise FarsightError(f"{what}: not valid JSON ({exc})") from None


# Typed reads of a parsed document's values: each names where the value was and what was expected.
# Numbers are checked as `not (lo <= x <= hi)`, which NaN fails (every comparison with it is false).


def table(value, where: str) -> dict:
    if not isinstance(value, dict):
        raise FarsightError(f"{where} must be a table (JSON object), got {_shown(value)}")
    return value


def array(value, where: str, max_len: int = 10_000_000) -> list:
    if not isinstance(value, list) or len(value) > max_len:
        raise FarsightError(f"{where} must be a list (of at most {max_len:,} items), got {_shown(value)}")
    return value


def number(value, where: str, lo: float = -1e12, hi: float = 1e12) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not (lo <= value <= hi):
        raise FarsightError(f"{where} must be a finite number in [{lo:g}, {hi:g}], got {_shown(value)}")
    return float(value)


def integer(value, where: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not (lo <= value <= hi):
        raise FarsightError(f"{where} must be an integer in [{lo}, {hi}], got {_shown(value)}")
    return value


def text(value, where: str, max_len: int = 255) -> str:
    if not isinstance(value, str) or not value or len(value) > max_len or "\x00" in value:
        raise FarsightError(
            f"{where} must be a non-empty string of at most {max_len} characters, got {_shown(value)}"
        )
    return value


def vector(value, n: int, where: str, lo: float = -1e12, hi: float = 1e12) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != n:
        raise FarsightError(f"{where} must be a list of {n} numbers, got {_shown(value)}")
    return tuple(number(v, where, lo, hi) for v in value)


def matrix(value, rows: int, cols: int, where: str):
    import numpy as np

    if not isinstance(value, list) or len(value) != rows:
        raise FarsightError(
            f"{where} must be a {rows}x{cols} matrix (a list of {rows} rows), got {_shown(value)}"
        )
    return np.array([vector(r, cols, where) for r in value], dtype=np.float64)


def _shown(value) -> str:
    r = repr(value)
    return r if len(r) <= 60 else r[:57] + "..."


PLAIN_NAME_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.")


def check_plain_name(name: str, what: str) -> str:
    """A name that becomes one folder: letters, digits, `_ - .`, not `.` or `..`."""
    if not isinstance(name, str) or not name or name in (".", "..") or set(name) - PLAIN_NAME_CHARS:
        raise FarsightError(f"{what} {name!r} must be a plain name (letters, digits, _ - .; no slashes)")
    return name


def resolve_inside(base: Path, name: str, what: str) -> Path:
    """`base / name`, refused when the name or a symlink on the way leads outside `base`."""
    pure = check_relative_name(name, what)
    base = Path(base)
    path = base.joinpath(*pure.parts)
    real_base = base.resolve()
    real = path.resolve()
    if real != real_base and real_base not in real.parents:
        raise FarsightError(f"{what}: {name!r} is a symlink that leads outside {base}")
    return path


def check_image_size(width: int, height: int, what: str) -> None:
    if width <= 0 or height <= 0 or width * height > MAX_IMAGE_PIXELS:
        raise FarsightError(
            f"{what}: declares a {width}x{height} image (limit {MAX_IMAGE_PIXELS / 1e6:.0f} megapixels): "
            "refused as a possible decompression bomb"
        )


def open_image(source, what: str):
    """PIL image (not yet decoded) whose declared size has been checked; `source` a path or bytes."""
    import io

    from PIL import Image

    try:
        with warnings.catch_warnings():  # Pillow warns from 89 MP; the limit here is ours
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(io.BytesIO(source) if isinstance(source, bytes | bytearray) else source)
    except Image.DecompressionBombError as exc:
        raise FarsightError(f"{what}: {exc} (refused as a possible decompression bomb)") from None
    except (OSError, SyntaxError) as exc:
        raise FarsightError(f"{what}: not a readable image ({exc})") from None
    check_image_size(*im.size, what)
    return im


def read_glb_json(path: Path, data: bytes | None = None) -> dict:
    """The JSON chunk of a binary glTF whose header and chunk lengths are checked against the bytes
    present (a truncated or lying file fails here, before any reader allocates what it claims)."""
    path = Path(path)
    size = path.stat().st_size if data is None else len(data)
    with open(path, "rb") if data is None else _bytes_file(data) as f:
        head = f.read(20)
        if len(head) < 20 or head[:4] != GLB_MAGIC:
            raise FarsightError(f"{path}: not a binary glTF (no 'glTF' header)")
        version, length, chunk_length, chunk_type = struct.unpack("<IIII", head[4:20])
        if version != 2:
            raise FarsightError(f"{path}: glTF binary version {version}; only version 2 is read")
        if length > size:
            raise FarsightError(f"{path}: header declares {length} bytes but the file has {size} (truncated)")
        if chunk_type != 0x4E4F534A or 20 + chunk_length > length:
            raise FarsightError(f"{path}: the first chunk is not a JSON chunk within the declared length")
        offset = 20 + chunk_length + (-chunk_length % 4)
        text = f.read(chunk_length)
        while offset + 8 <= length:
            f.seek(offset)
            (n, _kind) = struct.unpack("<II", f.read(8))
            if offset + 8 + n > length:
                raise FarsightError(
                    f"{path}: a chunk declares {n} bytes beyond the file's {length} (truncated or corrupt)"
                )
            offset += 8 + n + (-n % 4)
    return parse_json(text, f"{path}: the glTF JSON chunk")


def _bytes_file(data: bytes):
    import io

    return io.BytesIO(data)


def check_gltf_file(path: Path) -> None:
    """A .glb or .gltf that is safe to hand to trimesh: lengths consistent (glb), every buffer and
    image URI a small embedded `data:` URI or a file inside the mesh's folder, no URL."""
    path = Path(path)
    check_regular_file(path, "mesh")  # a FIFO would block trimesh's read forever
    suffix = path.suffix.lower()
    if suffix == ".glb":
        doc = read_glb_json(path)
    elif suffix == ".gltf":
        doc = parse_json(read_text(path, "glTF"), f"{path}: glTF")
    else:
        return
    for kind in ("buffers", "images"):
        for i, item in enumerate(doc.get(kind) or []):
            uri = item.get("uri") if isinstance(item, dict) else None
            if uri is None:
                continue
            where = f"{path}: {kind}[{i}].uri"
            if uri.startswith("data:"):
                if len(uri) > MAX_DATA_URI_BYTES * 4 // 3 + 256:
                    raise FarsightError(f"{where}: an embedded data URI over {MAX_DATA_URI_BYTES >> 20} MB")
                continue
            from urllib.parse import unquote

            target = resolve_inside(path.parent, unquote(uri), where)
            if not target.is_file():
                raise FarsightError(f"{where}: {uri!r} does not exist beside the mesh")


def check_tar_member(info, shard: Path, shard_size: int) -> None:
    """A tar member whose declared size fits in its shard (a lying header is a clear error, not a
    read to the end of the file)."""
    if info.size < 0 or info.offset_data + info.size > shard_size:
        raise FarsightError(
            f"{shard}: member {info.name!r} declares {info.size} bytes, beyond the end of the shard "
            f"({shard_size} bytes): truncated or corrupt"
        )
