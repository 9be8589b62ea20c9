"""Headless OpenGL for pyrender: EGL (default) or OSMesa, with multisampling turned off.

The platform must be chosen before PyOpenGL is first imported, so it is fixed per process. pyrender
always renders into a 4x MSAA framebuffer; depth resolved from it comes from one sample off the pixel
centre (errors of several per cent at range, mixed depths at edges), so our renderer subclass
allocates that framebuffer single-sampled: every pixel is then sampled at its centre. The subclass
also renders every pass double-sided (see SingleSampleRenderer). Those classes live in offscreen.py,
imported once the platform is chosen.
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path
from typing import Literal

import numpy as np

from ..errors import FarsightError

log = logging.getLogger(__name__)

BackendName = Literal["egl", "osmesa", "auto"]
SHADER_DIR = Path(__file__).parent / "shaders"


_PROBE_EGL = """
import importlib.util, os, sys, types
os.environ["PYOPENGL_PLATFORM"] = "egl"
# pyrender's own EGL platform code, without the package's __init__ (which imports trimesh, scipy and
# the viewer: 2.4 s of a 2.6 s probe on the 2-core VM; this way 0.2 s)
package = types.ModuleType("pyrender")
package.__path__ = list(importlib.util.find_spec("pyrender").submodule_search_locations)
sys.modules["pyrender"] = package
from pyrender.platforms import egl
p = egl.EGLPlatform(8, 8, device=egl.get_device_by_index(int(os.environ.get("EGL_DEVICE_ID", "0"))))
p.init_context()
p.make_current()
"""


def _egl_works() -> bool:
    """Try an EGL context in a child process (a failed EGL import would pin this process to EGL)."""
    import subprocess

    try:
        done = subprocess.run([sys.executable, "-c", _PROBE_EGL], capture_output=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return False
    if done.returncode != 0:
        log.info("EGL probe failed: %s", done.stderr.decode(errors="replace").strip().splitlines()[-1:])
    return done.returncode == 0


def select_platform(backend: BackendName) -> str:
    """Set PYOPENGL_PLATFORM for this process and return the platform name.

    auto: PYOPENGL_PLATFORM if set, else EGL when an EGL context can be made, else OSMesa.
    """
    wanted = backend
    if backend == "auto":
        wanted = os.environ.get("PYOPENGL_PLATFORM", "")
        if wanted not in ("egl", "osmesa"):
            wanted = "egl" if _egl_works() else "osmesa"
            if wanted == "osmesa":
                log.warning("EGL is not available here; falling back to OSMesa")
    if wanted not in ("egl", "osmesa"):
        raise FarsightError(f"unknown render backend {wanted!r}; use egl, osmesa or auto")
    current = os.environ.get("PYOPENGL_PLATFORM")
    if "OpenGL" in sys.modules and current and current != wanted:
        raise FarsightError(
            f"this process already uses the {current} OpenGL platform; "
            f"run the {wanted} backend in a new process"
        )
    os.environ["PYOPENGL_PLATFORM"] = wanted
    return wanted


def import_pyrender():
    """Import pyrender with a clear error when the system OpenGL libraries are missing."""
    if not hasattr(np, "infty"):
        # pyrender 0.1.45's Mesh.bounds uses np.infty, which numpy 2 removed.
        np.infty = np.inf
    try:
        import pyrender
    except (ImportError, OSError) as exc:
        raise FarsightError(
            f"cannot import pyrender ({exc}); install the headless OpenGL libraries with `make system-deps`"
        ) from None
    return pyrender


def make_offscreen(width: int, height: int, backend: BackendName):
    """An off-screen pyrender renderer with single-sampled framebuffers (offscreen.Offscreen) and the
    platform it runs on."""
    platform = select_platform(backend)
    import_pyrender()  # a clear error when the OpenGL libraries are missing
    from .offscreen import Offscreen

    try:
        return Offscreen(width, height), platform
    except Exception as exc:  # the platforms raise bare exceptions when no display/driver exists
        raise FarsightError(f"cannot create an off-screen {platform} OpenGL context: {exc}") from None
