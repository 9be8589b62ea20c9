"""Headless OpenGL for pyrender: EGL (default) or OSMesa, with multisampling turned off.

The platform must be chosen before PyOpenGL is first imported, so it is fixed per process. pyrender
always renders into a 4x MSAA framebuffer; depth resolved from it comes from one sample off the pixel
centre (errors of several per cent at range, mixed depths at edges), so our renderer subclass
allocates that framebuffer single-sampled: every pixel is then sampled at its centre. The subclass
also renders every pass double-sided (see SingleSampleRenderer).
"""

from __future__ import annotations

import os
import sys
from typing import Literal

from ..errors import FarsightError

BackendName = Literal["egl", "osmesa", "auto"]


def select_platform(backend: BackendName) -> str:
    """Set PYOPENGL_PLATFORM for this process and return the platform name."""
    wanted = backend
    if backend == "auto":
        wanted = os.environ.get("PYOPENGL_PLATFORM", "egl")
    if wanted not in ("egl", "osmesa"):
        raise FarsightError(f"unknown render backend {wanted!r}; use egl or osmesa")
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
    import numpy as np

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
    """An off-screen pyrender renderer with single-sampled framebuffers."""
    platform = select_platform(backend)
    pyrender = import_pyrender()
    import pyrender.renderer as module
    from OpenGL import GL

    class SingleSampleRenderer(pyrender.Renderer):
        """pyrender's renderer with single-sampled framebuffers and no back-face culling in any pass."""

        def _configure_main_framebuffer(self):
            # pyrender hard-codes 4 samples; 0 makes the "multisample" buffers ordinary ones, so
            # the blit in _read_main_framebuffer copies exact per-pixel-centre values.
            original = module.glRenderbufferStorageMultisample

            def single(target, _samples, fmt, w, h):
                return original(target, 0, fmt, w, h)

            module.glRenderbufferStorageMultisample = single
            try:
                super()._configure_main_framebuffer()
            finally:
                module.glRenderbufferStorageMultisample = original

        def _sorted_mesh_nodes(self, scene):
            # pyrender draws the nodes of a set, in an order that changes between runs; where two
            # surfaces tie in depth the first drawn wins, so a fixed order (by name) keeps the
            # pixels the same from run to run.
            nodes = sorted(scene.mesh_nodes, key=lambda n: (n.mesh.is_transparent, n.name or ""))
            return nodes

        def _bind_and_draw_primitive(self, primitive, pose, program, flags):
            # Ground truth sees a surface from both sides (reconstructed meshes have no consistent
            # winding). pyrender always culls back faces in its SEG and DEPTH_ONLY passes, so the
            # colour, depth and label passes would disagree; keep culling off in all of them.
            original = module.glEnable

            def enable_except_culling(cap):
                if cap != GL.GL_CULL_FACE:
                    original(cap)

            module.glEnable = enable_except_culling
            try:
                GL.glDisable(GL.GL_CULL_FACE)
                super()._bind_and_draw_primitive(primitive, pose, program, flags)
            finally:
                module.glEnable = original

    class Offscreen(pyrender.OffscreenRenderer):
        def _create(self):
            super()._create()
            self._renderer = SingleSampleRenderer(self.viewport_width, self.viewport_height)

    try:
        return Offscreen(width, height), platform
    except Exception as exc:  # the platforms raise bare exceptions when no display/driver exists
        raise FarsightError(f"cannot create an off-screen {platform} OpenGL context: {exc}") from None
