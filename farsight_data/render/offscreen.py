"""The off-screen pyrender classes (see backend.py's docstring for why they exist).

Importing this module imports pyrender and PyOpenGL, which fix the OpenGL platform of the process:
import it only after `backend.select_platform` (as `backend.make_offscreen` does).
"""

from __future__ import annotations

import numpy as np
from OpenGL import GL

from .backend import SHADER_DIR, import_pyrender

pyrender = import_pyrender()
module = pyrender.renderer  # its GL entry points are patched around single calls below
shader_module = pyrender.shader_program


class LinearDepthShaders(pyrender.shader_program.ShaderProgramCache):
    """Answers every program request with the linear-depth vertex shader and `fragment` (keeping
    pyrender's defines)."""

    def __init__(self, shader_dir: str, fragment: str) -> None:
        super().__init__(shader_dir=shader_dir)
        self.fragment = fragment

    def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
        return super().get_program("linear_depth.vert", self.fragment, None, defines)


class PatchError(RuntimeError):
    """pyrender's shaders are not those the one-pass program patches (a pyrender other than the
    pinned one): the renderer falls back to its separate passes."""


class _DepthAndClassProgram(pyrender.shader_program.ShaderProgram):
    """pyrender's mesh or flat program, patched as it is loaded to write two render targets: its
    colour at location 0 and (eye-space z-depth, class id / 255) at location 1. The depth is the
    linear-depth pass's (linear_depth.vert: float64 model-to-camera from hi + lo halves); the
    rasterised position and the colour are pyrender's own expressions, untouched."""

    VERTEX = (
        (
            "uniform mat4 P;\n",
            "uniform mat4 P;\nuniform mat4 model_to_camera_hi;\nuniform mat4 model_to_camera_lo;\n"
            "out float eye_depth;\n",
        ),
        (
            "    gl_Position = P * V * M * inst_m * vec4(position, 1);\n",
            "    gl_Position = P * V * M * inst_m * vec4(position, 1);\n"
            "    dmat4 model_to_camera = dmat4(model_to_camera_hi) + dmat4(model_to_camera_lo);\n"
            "    eye_depth = float(-(model_to_camera * dmat4(inst_m) * dvec4(position, 1.0)).z);\n",
        ),
    )
    FRAGMENT = (
        (
            "out vec4 frag_color;\n",
            "layout(location = 0) out vec4 frag_color;\nlayout(location = 1) out vec4 depth_and_class;\n"
            "in float eye_depth;\nuniform float class_value;\n",
        ),
    )

    def _load(self, shader_filename):
        text = super()._load(shader_filename)
        vertex = shader_filename.endswith(".vert")
        edits = self.VERTEX if vertex else self.FRAGMENT
        for old, new in edits:
            if text.count(old) != 1:  # pyrender is pinned; a new release must be read again
                raise PatchError(f"{shader_filename}: expected one {old.strip()!r} to patch")
            text = text.replace(old, new)
        text = text.replace("#version 330 core", "#version 410 core", 1)  # dmat4 (as linear_depth.vert)
        if not vertex:  # main is the last function of both fragment shaders
            end = text.rindex("}")
            text = text[:end] + "    depth_and_class = vec4(eye_depth, class_value, 0.0, 0.0);\n" + text[end:]
        return text


class DepthAndClassShaders(pyrender.shader_program.ShaderProgramCache):
    """pyrender's programs for the colour pass (mesh or flat, with pyrender's defines), each as a
    _DepthAndClassProgram."""

    PATCHED = ("mesh.vert", "mesh.frag", "flat.vert", "flat.frag")

    def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
        import os

        import OpenGL

        if vertex_shader not in self.PATCHED or fragment_shader not in self.PATCHED or geometry_shader:
            raise PatchError(f"no one-pass program for {vertex_shader} + {fragment_shader}")
        defines = defines or {}
        key = (
            OpenGL.contextdata.getContext(),
            vertex_shader,
            fragment_shader,
            tuple(sorted(defines.items())),
        )
        if key not in self._program_cache:
            self._program_cache[key] = _DepthAndClassProgram(
                os.path.join(self.shader_dir, vertex_shader),
                os.path.join(self.shader_dir, fragment_shader),
                None,
                defines,
            )
        return self._program_cache[key]


class SingleSampleRenderer(pyrender.Renderer):
    """pyrender's renderer with single-sampled framebuffers, no back-face culling in any pass,
    a fixed draw order, a colour pass that shades each pixel once (`depth_prepass`), a precise
    linear-depth pass (`render_eye_depth`) and the same pass writing the class id beside the depth
    into a float target (`render_labelled_depth`).

    The depth pre-pass: with `depth_prepass` set, a colour pass runs pyrender's forward pass twice
    with the same programs and uniforms. The first writes depth only (colour writes masked, so
    llvmpipe runs no fragment shading); the second shades with the depth test EQUAL and depth
    writes off, so only each pixel's nearest surface is shaded: lit shading is most of a colour
    pass's cost, and a street view draws several surfaces over most pixels. The same pixels win as
    in one pass with LESS: GL's invariance rules keep a program's fragment depths the same when
    only masks and tests change, and where surfaces tie in depth the stencil lets the first drawn
    fragment through, as LESS does. Blended (transparent) surfaces would be hidden by the pre-pass,
    so a scene with any is drawn in one pass."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._depth_shaders = LinearDepthShaders(str(SHADER_DIR), "linear_depth.frag")
        self._labelled_shaders = LinearDepthShaders(str(SHADER_DIR), "labelled_depth.frag")
        self._depth_pass_view = None  # (4, 4) float64 world-to-camera while the depth pass runs
        self._float_target = False  # the depth pass draws into _float_fb (depth, class id)
        self._float_fb = None  # (framebuffer, colour renderbuffer, depth renderbuffer)
        self.skip_depth_readback = False  # set by Offscreen.render_color
        self.depth_prepass = False  # set by Offscreen.render_color
        self._prepass_stage: str | None = None  # "depth" or "shade" while a pre-passed pass runs
        self._uniform_locations: dict[tuple[int, str], int] = {}
        # one pass: the colour pass also writes (depth, class) into a second target (see
        # Offscreen.render_all); set while such a pass runs
        self._one_pass_shaders = DepthAndClassShaders()
        self._one_pass: dict[int, float] | None = None  # id(primitive) -> class id / 255
        self._one_pass_view = None  # (4, 4) float64 world-to-camera
        self._one_pass_result = None  # (H, W, 4) float32 (depth, class / 255, 0, 0) read back
        self._aux_rb = None  # RGBA32F renderbuffer at COLOR_ATTACHMENT1 of pyrender's main framebuffer

    def _uniform_location(self, program_id: int, name: str) -> int:
        key = (program_id, name)
        loc = self._uniform_locations.get(key)
        if loc is None:
            loc = self._uniform_locations[key] = int(GL.glGetUniformLocation(program_id, name))
        return loc

    def render(self, scene, flags, seg_node_map=None):
        # pyrender asks the driver for a uniform's location on every set (about 200 times a pass);
        # a linked program's locations never change, and this renderer's programs live as long as
        # it does (its program caches are cleared only in delete), so each is asked once
        original = shader_module.glGetUniformLocation
        shader_module.glGetUniformLocation = self._uniform_location
        clear = module.glClear
        if self._one_pass is not None:
            # pyrender clears every draw buffer to the background; the second target's "no
            # surface" is 0 (as the depth pass clears to), so it is cleared again after each clear
            # (under the pre-pass's colour mask, like the first target)
            def clear_both(mask):
                clear(mask)
                if mask & GL.GL_COLOR_BUFFER_BIT:
                    GL.glClearBufferfv(GL.GL_COLOR, 1, np.zeros(4, np.float32))

            module.glClear = clear_both
        try:
            return super().render(scene, flags, seg_node_map)
        finally:
            shader_module.glGetUniformLocation = original
            module.glClear = clear

    def _forward_pass(self, scene, flags, seg_node_map=None):
        if not self.depth_prepass:
            return super()._forward_pass(scene, flags, seg_node_map)
        try:
            self._prepass_stage = "depth"
            super()._forward_pass(scene, flags, seg_node_map)
            self._prepass_stage = "shade"
            return super()._forward_pass(scene, flags, seg_node_map)
        finally:
            self._prepass_stage = None
            GL.glColorMask(GL.GL_TRUE, GL.GL_TRUE, GL.GL_TRUE, GL.GL_TRUE)
            GL.glDepthMask(GL.GL_TRUE)
            GL.glDepthFunc(GL.GL_LESS)
            GL.glDisable(GL.GL_STENCIL_TEST)

    def _configure_forward_pass_viewport(self, flags):
        if not self._float_target:
            super()._configure_forward_pass_viewport(flags)
            if flags & pyrender.RenderFlags.OFFSCREEN:  # draw buffers are the framebuffer's state
                targets = [GL.GL_COLOR_ATTACHMENT0] + (
                    [GL.GL_COLOR_ATTACHMENT1] if self._one_pass is not None else []
                )
                GL.glDrawBuffers(len(targets), targets)
            if self._prepass_stage == "depth":  # pyrender's clear then clears the depth only
                GL.glColorMask(GL.GL_FALSE, GL.GL_FALSE, GL.GL_FALSE, GL.GL_FALSE)
            elif self._prepass_stage == "shade":  # ... and the colour only
                GL.glColorMask(GL.GL_TRUE, GL.GL_TRUE, GL.GL_TRUE, GL.GL_TRUE)
                GL.glDepthMask(GL.GL_FALSE)
                GL.glDepthFunc(GL.GL_EQUAL)
                GL.glClearStencil(0)
                GL.glStencilMask(0xFF)
                GL.glClear(GL.GL_STENCIL_BUFFER_BIT)
                GL.glEnable(GL.GL_STENCIL_TEST)
                # the first fragment at the nearest depth wins a pixel, later ties fail
                GL.glStencilFunc(GL.GL_EQUAL, 0, 0xFF)
                GL.glStencilOp(GL.GL_KEEP, GL.GL_KEEP, GL.GL_INCR)
            return
        w, h = self.viewport_width, self.viewport_height
        if self._float_fb is None:
            colour, depth = GL.glGenRenderbuffers(2)
            GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, colour)
            GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_RGBA32F, w, h)
            GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, depth)
            # the depth test's own buffer as pyrender's: the same surface wins every pixel
            GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_DEPTH_COMPONENT24, w, h)
            fb = GL.glGenFramebuffers(1)
            GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, fb)
            GL.glFramebufferRenderbuffer(
                GL.GL_DRAW_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_RENDERBUFFER, colour
            )
            GL.glFramebufferRenderbuffer(
                GL.GL_DRAW_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT, GL.GL_RENDERBUFFER, depth
            )
            self._float_fb = (fb, colour, depth)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, self._float_fb[0])
        GL.glViewport(0, 0, w, h)
        GL.glEnable(GL.GL_DEPTH_TEST)
        GL.glDepthMask(GL.GL_TRUE)
        GL.glDepthFunc(GL.GL_LESS)
        GL.glDepthRange(0.0, 1.0)

    def _read_main_framebuffer(self, scene, flags):
        if self._prepass_stage == "depth":
            return None, None
        if self._float_target:
            w, h = self.viewport_width, self.viewport_height
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._float_fb[0])
            data = GL.glReadPixels(0, 0, w, h, GL.GL_RGBA, GL.GL_FLOAT)
            return np.flip(np.frombuffer(data, dtype=np.float32).reshape(h, w, 4), axis=0), None
        if not self.skip_depth_readback:
            return super()._read_main_framebuffer(scene, flags)
        # colour only: pyrender would also read back and linearise the 24-bit depth buffer
        # (a few ms per pass) that the precise pass makes redundant
        w, h = self._main_fb_dims
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._main_fb_ms)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, self._main_fb)
        GL.glBlitFramebuffer(0, 0, w, h, 0, 0, w, h, GL.GL_COLOR_BUFFER_BIT, GL.GL_NEAREST)
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._main_fb)
        fmt, channels = (GL.GL_RGBA, 4) if flags & pyrender.RenderFlags.RGBA else (GL.GL_RGB, 3)
        data = GL.glReadPixels(0, 0, w, h, fmt, GL.GL_UNSIGNED_BYTE)
        color = np.flip(np.frombuffer(data, dtype=np.uint8).reshape(h, w, channels), axis=0)
        if self._one_pass is not None:
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._main_fb_ms)
            GL.glReadBuffer(GL.GL_COLOR_ATTACHMENT1)
            data = GL.glReadPixels(0, 0, w, h, GL.GL_RGBA, GL.GL_FLOAT)  # PyOpenGL 3.1.0 knows no GL_RG
            GL.glReadBuffer(GL.GL_COLOR_ATTACHMENT0)
            self._one_pass_result = np.flip(np.frombuffer(data, dtype=np.float32).reshape(h, w, 4), axis=0)
        return color, None

    def read_depth_buf(self):
        # OSMesa path of OffscreenRenderer.render
        return None if self.skip_depth_readback else super().read_depth_buf()

    def _get_primitive_program(self, primitive, flags, program_flags):
        if self._depth_pass_view is None and self._one_pass is None:
            return super()._get_primitive_program(primitive, flags, program_flags)
        if self._one_pass is not None:  # both stages of a pre-pass: the same program, the same depths
            ours = self._one_pass_shaders
        else:
            ours = self._labelled_shaders if self._float_target else self._depth_shaders
        pyrender_shaders, self._program_cache = self._program_cache, ours
        try:
            return super()._get_primitive_program(primitive, flags, program_flags)
        finally:
            self._program_cache = pyrender_shaders

    def delete(self):
        self._uniform_locations.clear()
        self._depth_shaders.clear()
        self._labelled_shaders.clear()
        self._one_pass_shaders.clear()
        if self._float_fb is not None:
            fb, colour, depth = self._float_fb
            GL.glDeleteFramebuffers(1, [fb])
            GL.glDeleteRenderbuffers(2, [colour, depth])
            self._float_fb = None
        super().delete()

    def _configure_main_framebuffer(self):
        # pyrender hard-codes 4 samples; 0 makes the "multisample" buffers ordinary ones, so
        # the blit in _read_main_framebuffer copies exact per-pixel-centre values.
        # Its depth buffers get a stencil (the depth pre-pass's tie rule); same 24 depth bits.
        storage, storage_ms = module.glRenderbufferStorage, module.glRenderbufferStorageMultisample
        attach = module.glFramebufferRenderbuffer

        def with_stencil(fmt):
            return GL.GL_DEPTH24_STENCIL8 if fmt == GL.GL_DEPTH_COMPONENT24 else fmt

        def single(target, _samples, fmt, w, h):
            return storage_ms(target, 0, with_stencil(fmt), w, h)

        def plain(target, fmt, w, h):
            return storage(target, with_stencil(fmt), w, h)

        def attach_stencil_too(target, point, kind, buffer):
            point = GL.GL_DEPTH_STENCIL_ATTACHMENT if point == GL.GL_DEPTH_ATTACHMENT else point
            return attach(target, point, kind, buffer)

        module.glRenderbufferStorageMultisample, module.glRenderbufferStorage = single, plain
        module.glFramebufferRenderbuffer = attach_stencil_too
        try:
            super()._configure_main_framebuffer()
        finally:
            module.glRenderbufferStorageMultisample, module.glRenderbufferStorage = storage_ms, storage
            module.glFramebufferRenderbuffer = attach
        if self._aux_rb is None:  # (depth, class) of a one-pass render, beside the colour
            self._aux_rb = int(GL.glGenRenderbuffers(1))
            GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, self._aux_rb)
            w, h = self._main_fb_dims
            GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_RGBA32F, w, h)
            GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, self._main_fb_ms)
            GL.glFramebufferRenderbuffer(
                GL.GL_DRAW_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT1, GL.GL_RENDERBUFFER, self._aux_rb
            )

    def _delete_main_framebuffer(self):
        if self._aux_rb is not None:
            GL.glDeleteRenderbuffers(1, [self._aux_rb])
            self._aux_rb = None
        super()._delete_main_framebuffer()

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
        # In the depth pass, blending is off too (materials with alphaMode BLEND would mix the
        # depth bits with the cleared background).
        original = module.glEnable
        depth_pass = self._depth_pass_view is not None
        one_pass = self._one_pass is not None
        blocked = (GL.GL_CULL_FACE, GL.GL_BLEND) if depth_pass else (GL.GL_CULL_FACE,)

        def enable_except_blocked(cap):
            if cap not in blocked:
                original(cap)
                if one_pass and cap == GL.GL_BLEND:  # a blended colour, never a blended depth
                    GL.glDisablei(GL.GL_BLEND, 1)

        module.glEnable = enable_except_blocked
        try:
            for cap in blocked:
                GL.glDisable(cap)
            view = self._depth_pass_view if depth_pass else self._one_pass_view if one_pass else None
            if view is not None:
                # model-to-camera composed in float64 and handed over as a float32 pair (hi + lo
                # carries ~48 bits); PyOpenGL finds no glUniformMatrix4dv under OSMesa.
                mv = view @ pose
                hi = mv.astype(np.float32)
                lo = (mv - hi).astype(np.float32)
                for name, m in (("model_to_camera_hi", hi), ("model_to_camera_lo", lo)):
                    loc = self._uniform_location(program._program_id, name)
                    GL.glUniformMatrix4fv(loc, 1, GL.GL_TRUE, np.ascontiguousarray(m))
            if one_pass:
                loc = self._uniform_location(program._program_id, "class_value")
                GL.glUniform1f(loc, self._one_pass[id(primitive)])
            super()._bind_and_draw_primitive(primitive, pose, program, flags)
        finally:
            module.glEnable = original


class Offscreen(pyrender.OffscreenRenderer):
    depth_prepass = True
    """`render_color` shades each pixel once (see SingleSampleRenderer); False: one plain pass"""

    def _create(self):
        super()._create()
        self._renderer = SingleSampleRenderer(self.viewport_width, self.viewport_height)

    def render_color(self, scene, flags=pyrender.RenderFlags.NONE, seg_node_map=None) -> np.ndarray:
        """`render` without reading back the 24-bit depth buffer; returns the colour image only."""
        renderer = self._renderer
        renderer.skip_depth_readback = True
        # lit shading only (flat and label colours cost little per pixel), opaque scenes only
        renderer.depth_prepass = (
            self.depth_prepass
            and self._platform.supports_framebuffers()
            and not flags & (pyrender.RenderFlags.FLAT | pyrender.RenderFlags.SEG)
            and not any(n.mesh.is_transparent for n in scene.mesh_nodes if n.mesh.is_visible)
        )
        try:
            color, _ = self.render(scene, flags=flags, seg_node_map=seg_node_map)
        finally:
            renderer.skip_depth_readback = False
            renderer.depth_prepass = False
        return color

    def render_eye_depth(self, scene, camera_pose_gl: np.ndarray) -> np.ndarray:
        """(H, W) float32 eye-space z-depth (metres when the scene is), 0 where nothing was drawn.

        Runs pyrender's FLAT pass with the linear-depth shaders: same geometry, same coverage
        and same depth test as the colour pass, but the value written is the float32 depth.
        """
        renderer = self._renderer
        background = scene.bg_color.copy()
        scene.bg_color = np.zeros(4)  # cleared pixels decode to 0.0 (no surface)
        renderer._depth_pass_view = np.linalg.inv(np.asarray(camera_pose_gl, dtype=np.float64))
        flags = pyrender.RenderFlags.FLAT | pyrender.RenderFlags.RGBA
        self._platform.make_current()
        renderer.skip_depth_readback = True
        try:
            if self._platform.supports_framebuffers():  # EGL
                rgba, _ = renderer.render(scene, flags | pyrender.RenderFlags.OFFSCREEN)
            else:  # OSMesa renders into its own buffer; pyrender would read it back as RGB only
                renderer.render(scene, flags)
                w, h = self.viewport_width, self.viewport_height
                data = GL.glReadPixels(0, 0, w, h, GL.GL_RGBA, GL.GL_UNSIGNED_BYTE)
                rgba = np.flip(np.frombuffer(data, dtype=np.uint8).reshape(h, w, 4), axis=0)
        finally:
            renderer.skip_depth_readback = False
            renderer._depth_pass_view = None
            scene.bg_color = background
            self._platform.make_uncurrent()
        return np.ascontiguousarray(rgba).view("<f4")[..., 0].copy()

    def one_pass_possible(self, scene, seg_node_map) -> bool:
        """Whether `render_all` can draw this scene: framebuffer objects (EGL; OSMesa renders into
        its own buffer) and a class for every mesh node (the label pass skips a node without one,
        the colour pass would not)."""
        return bool(self._platform.supports_framebuffers()) and all(
            n in seg_node_map for n in scene.mesh_nodes
        )

    def render_all(self, scene, camera_pose_gl: np.ndarray, seg_node_map, flags=pyrender.RenderFlags.NONE):
        """(rgb, depth, labels) in one colour pass (with its depth pre-pass where `render_color`
        has one): the colour of `render_color`, and in a second render target the float32
        eye-space z-depth of `render_eye_depth` (the same float64 model-to-camera) and the class id
        of `render_labelled_depth`, from the fragment that shades each pixel. GL's invariance
        rules keep the same fragments as the separate passes (tested against them)."""
        renderer = self._renderer
        classes = {}
        for node in scene.mesh_nodes:
            value = seg_node_map[node]
            value = value[0] if isinstance(value, list | tuple | np.ndarray) else value
            for primitive in node.mesh.primitives:
                classes[id(primitive)] = float(value) / 255.0
        renderer._one_pass = classes
        renderer._one_pass_view = np.linalg.inv(np.asarray(camera_pose_gl, dtype=np.float64))
        try:
            rgb = self.render_color(scene, flags=flags)
            rg = renderer._one_pass_result
        finally:
            renderer._one_pass = None
            renderer._one_pass_view = None
            renderer._one_pass_result = None
        labels = np.rint(rg[..., 1] * 255.0).astype(np.uint8)
        return rgb, np.ascontiguousarray(rg[..., 0]), labels

    @property
    def labels_with_depth(self) -> bool:
        """Whether `render_labelled_depth` works here: it needs framebuffer objects (EGL), which
        OSMesa's own buffer is not."""
        return bool(self._platform.supports_framebuffers())

    def render_labelled_depth(self, scene, camera_pose_gl: np.ndarray, seg_node_map) -> tuple:
        """(depth, labels) in one pass: the (H, W) float32 eye-space z-depth of
        `render_eye_depth` (the same vertex shader, coverage and depth test, so the same bits)
        and the (H, W) uint8 class id of each pixel's surface from `seg_node_map` (0 where
        nothing was drawn), written side by side into a float32 target. EGL only."""
        renderer = self._renderer
        renderer._depth_pass_view = np.linalg.inv(np.asarray(camera_pose_gl, dtype=np.float64))
        renderer._float_target = True
        flags = pyrender.RenderFlags.SEG | pyrender.RenderFlags.RGBA | pyrender.RenderFlags.OFFSCREEN
        self._platform.make_current()
        try:
            rg, _ = renderer.render(scene, flags, seg_node_map=seg_node_map)
        finally:
            renderer._float_target = False
            renderer._depth_pass_view = None
            self._platform.make_uncurrent()
        labels = np.rint(rg[..., 1] * 255.0).astype(np.uint8)
        return np.ascontiguousarray(rg[..., 0]), labels
