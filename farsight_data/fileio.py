"""Atomic writes, hashing and provenance: every output is written under a temporary name and renamed
when complete, so an interrupted run never leaves something that looks finished."""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import json
import os
import platform
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from .errors import FarsightError

_TRACKED_PACKAGES = (
    "farsight-data",
    "numpy",
    "trimesh",
    "pyrender",
    "PyOpenGL",
    "openexr",
    "pillow",
    "opencv-python-headless",
    "webdataset",
    "pyproj",
    "embreex",
    "torch",
)


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """sha256 (hex) of a regular file's bytes (a FIFO, which would block the read, is refused)."""
    from .untrusted import check_regular_file

    check_regular_file(path, "input")
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def content_key(obj: Any) -> str:
    """sha256 (hex) of `obj` as sorted-key JSON (anything JSON cannot hold as its str): the key of a
    stage's settings and inputs, so an unchanged stage is recognised and reused."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def package_versions() -> dict[str, str]:
    """Versions of the packages whose behaviour shapes our outputs (absent ones are left out)."""
    versions = {"python": platform.python_version()}
    for name in _TRACKED_PACKAGES:
        with contextlib.suppress(importlib.metadata.PackageNotFoundError):
            versions[name] = importlib.metadata.version(name)
    return versions


def machine_info() -> dict[str, Any]:
    """The machine an output was made on: the same code, inputs and seed give the same bytes on one
    machine, but llvmpipe's rasteriser and CPU torch pick their code paths by the CPU, so an output
    says which CPU made it (what is unknown is left out)."""
    info: dict[str, Any] = {"arch": platform.machine(), "cores": os.cpu_count()}
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text(errors="replace").splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.partition(":")[2].strip()
                break
    if "cpu" not in info and platform.processor():
        info["cpu"] = platform.processor()
    return {k: v for k, v in info.items() if v}


@contextlib.contextmanager
def atomic_path(final: Path) -> Iterator[Path]:
    """Yield a temporary path beside `final`; on success rename it to `final`, on failure remove it."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        tmp.chmod(0o644)  # mkstemp makes owner-only files; outputs are ordinary files
        os.replace(tmp, final)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_json_atomic(path: Path, data: Any) -> None:
    """Standard JSON, atomically. A value that is not finite (NaN, inf) is refused, naming where it
    is: an output of ours never publishes one (a metric with nothing to average is null: see
    nan_to_null)."""
    try:
        text = json.dumps(data, indent=2, sort_keys=False, allow_nan=False)
    except ValueError:
        where = _non_finite(data, "") or "a value"
        raise FarsightError(f"{path}: {where} is not finite (NaN or infinity); nothing written") from None
    with atomic_path(path) as tmp:
        tmp.write_text(text + "\n")


def _non_finite(value: Any, where: str) -> str | None:
    """The key path of the first NaN or infinity in `value` (dicts, lists, floats), or None."""
    if isinstance(value, float):
        return None if value == value and value not in (float("inf"), float("-inf")) else where or "value"
    if isinstance(value, dict):
        items = ((f"{where}.{k}" if where else str(k), v) for k, v in value.items())
    elif isinstance(value, list | tuple):
        items = ((f"{where}[{i}]", v) for i, v in enumerate(value))
    else:
        return None
    for key, v in items:
        found = _non_finite(v, key)
        if found:
            return found
    return None


def nan_to_null(value: Any) -> Any:
    """`value` with every NaN float as None: a statistic of nothing (an empty depth bin, no pixels
    of a class) is written as null, which standard JSON has. Infinities are left to be refused."""
    if isinstance(value, float):
        return None if value != value else value
    if isinstance(value, dict):
        return {k: nan_to_null(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [nan_to_null(v) for v in value]
    return value


def read_json(path: Path, what: str) -> Any:
    """A JSON document from a regular file, strictly (untrusted.parse_json); one error naming it."""
    from .untrusted import parse_json, read_text

    return parse_json(read_text(path, what), f"{what} {path}")


def read_toml(path: Path, what: str) -> dict[str, Any]:
    """A TOML file as a dict; a missing or invalid file is one error naming it (seeds, recipes).
    The bytes are parsed as data only: TOML has no way to run anything."""
    import tomllib

    from .untrusted import read_text

    text = read_text(path, what)
    try:
        return tomllib.loads(text)
    except RecursionError:
        raise FarsightError(f"{path}: not valid TOML (nested too deeply)") from None
    except tomllib.TOMLDecodeError as exc:
        raise FarsightError(f"{path}: not valid TOML ({exc})") from None


def check_writable_dir(path: Path, what: str) -> None:
    """Create `path` if needed and make sure we can write into it, with one clear error otherwise."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=path, prefix=".write-test-", delete=True)
        probe.close()
    except OSError as exc:
        raise FarsightError(f"{what}: cannot write to {path} ({exc.strerror or exc})") from None


@contextlib.contextmanager
def atomic_dir(final: Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary directory beside `final`; on success it replaces `final` (which must be
    absent or empty unless `overwrite`), on failure it is removed: never a half-written directory."""
    final = Path(final)
    if final.exists() and any(final.iterdir()) and not overwrite:
        raise FarsightError(f"output {final} exists and is not empty")
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent))
    try:
        yield tmp
        tmp.chmod(0o755)  # mkdtemp makes owner-only folders; outputs are ordinary folders
        replace_dir(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def replace_dir(tmp_dir: Path, final_dir: Path) -> None:
    """Move a completed temporary directory into place, removing what was there."""
    if final_dir.exists():
        shutil.rmtree(final_dir)
    os.replace(tmp_dir, final_dir)
