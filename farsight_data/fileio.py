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
    "webdataset",
    "pyproj",
    "embreex",
    "torch",
)


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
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
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n")


def read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise FarsightError(f"{what}: {path} does not exist") from None
    except json.JSONDecodeError as exc:
        raise FarsightError(f"{what}: {path} is not valid JSON ({exc})") from None


def read_toml(path: Path, what: str) -> dict[str, Any]:
    """A TOML file as a dict; a missing or invalid file is one error naming it (seeds, recipes).
    The bytes are parsed as data only: TOML has no way to run anything."""
    import tomllib

    try:
        return tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise FarsightError(f"{what} {path} does not exist") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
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
