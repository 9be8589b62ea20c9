"""Render a city: RGB, metric z-depth and semantic ids for an OpenCV `cam_to_world` pose.

The scene (mesh, lights, camera) is uploaded once per city; each frame only moves the camera node.
The mesh nodes carry `model_to_world`, so the camera, depth and near/far are all in world metres.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ..city import City
from ..errors import FarsightError
from .backend import BackendName, make_offscreen
from .camera import Intrinsics, opencv_to_opengl
from .look import DEFAULT_SUN_AZIMUTH_DEG, DEFAULT_SUN_ELEVATION_DEG, DEFAULT_SUN_RGB, SKY_RGB

log = logging.getLogger(__name__)

# The precise pass still needs the 24-bit depth test to accept a fragment; a surface at 999.9 m
# quantises to 1.0 (= the cleared value) with far = 1000, so the raster far plane sits 10% further
# out and the [near, far] cut is made on the exact depth instead.
RASTER_FAR_MARGIN = 1.1
TILE_AUTO_TRIANGLES = 2_000_000
TILE_AUTO_M = 500.0


MAX_SIDE_PX = 16384
"""largest image side rendered (the GL framebuffer limit of common drivers)"""
MAX_FAR_M = 1e6
"""farthest far plane: the depth contract is 0.1 to 1000 m; past 1e6 m the projection overflows float32"""


@dataclass(frozen=True)
class RenderConfig:
    intrinsics: Intrinsics = Intrinsics()
    """the pinhole camera: image size and focal lengths in pixels ([render.intrinsics] in recipes)"""
    near_m: float = 0.1
    """near clipping plane, metres"""
    far_m: float = 1000.0
    """far clipping plane, metres; nothing beyond it has depth"""
    gl: BackendName = "auto"
    """headless OpenGL platform: egl (Mesa or NVIDIA), osmesa, or auto (EGL if it works, else OSMesa)"""
    depth: Literal["precise", "zbuffer"] = "precise"
    """precise: float32 eye-space z from a dedicated pass (relative error ~1e-7 to 1000 m);
    zbuffer: pyrender's 24-bit depth buffer (relative error ~ z / near * 2^-24; loses z >= 999.5 m)"""
    tile_m: float | None = None
    """split the mesh into square tiles of this side (world metres) and draw only the tiles a frame's
    frustum reaches within the far plane; 0: never; None: 500 m tiles for meshes of more than
    TILE_AUTO_TRIANGLES triangles"""

    def __post_init__(self) -> None:
        from ..config import check_range

        i = self.intrinsics
        if not (1 <= i.width <= MAX_SIDE_PX and 1 <= i.height <= MAX_SIDE_PX):
            raise FarsightError(
                f"image size must be 1 to {MAX_SIDE_PX} pixels a side, got {i.width}x{i.height}"
            )
        if not (0 < i.fx < 1e7 and 0 < i.fy < 1e7):
            raise FarsightError(f"focal lengths must be finite and > 0 pixels, got fx={i.fx} fy={i.fy}")
        for name, c in (("cx", i.cx), ("cy", i.cy)):
            check_range(f"principal point {name}", c, -1e7, 1e7)
        # written so that NaN and inf fail; the far plane stays where float32 depth can hold it
        if not (0 < self.near_m < self.far_m <= MAX_FAR_M):
            raise FarsightError(
                f"need 0 < near < far <= {MAX_FAR_M:g} m, got near={self.near_m} far={self.far_m}"
            )
        if self.tile_m is not None:
            check_range("tile size (metres, 0: no tiling)", self.tile_m, 0.0, 1e6)

    def tile_size(self, triangles: int) -> float:
        """The tile side in metres this config asks for with a mesh of `triangles` (0: no tiling)."""
        if self.tile_m is None:
            return TILE_AUTO_M if triangles > TILE_AUTO_TRIANGLES else 0.0
        return self.tile_m


@dataclass
class RenderedFrame:
    rgb: np.ndarray
    """(H, W, 3) uint8"""
    depth_m: np.ndarray
    """(H, W) float32 z-depth along the optical axis, metres; 0 = no surface in [near, far]"""
    semantics: np.ndarray
    """(H, W) uint8 class ids (0 sky/none ... 4 object, 255 unknown)"""


@dataclass(frozen=True)
class LabelledMesh:
    name: str
    mesh: object
    """trimesh.Trimesh in the model frame"""
    class_id: int


def load_city_meshes(city: City) -> list[LabelledMesh]:
    """The city's mesh file as named geometries in the model frame, each with its semantic class."""
    import trimesh

    from ..untrusted import check_gltf_file

    try:
        check_gltf_file(city.mesh_path)  # lengths and URIs before trimesh reads anything
        loaded = trimesh.load(city.mesh_path, force="scene", process=False)
    except FarsightError as exc:
        raise FarsightError(f"mesh does not load: {exc}") from None
    except Exception as exc:
        raise FarsightError(f"mesh {city.mesh_path} does not load: {exc}") from None
    meshes = []
    for node in loaded.graph.nodes_geometry:
        transform, geom_name = loaded.graph[node]
        geom = loaded.geometry[geom_name]
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        if not np.allclose(transform, np.eye(4)):
            geom = geom.copy()
            geom.apply_transform(transform)
        meshes.append(LabelledMesh(str(geom_name), geom, city.geometry_class(str(geom_name))))
    if not meshes:
        raise FarsightError(f"mesh {city.mesh_path} has no triangles")
    return meshes


def split_into_tiles(
    meshes: list[LabelledMesh], model_to_world: np.ndarray, tile_m: float
) -> list[LabelledMesh]:
    """Each mesh cut into square world-frame tiles of side `tile_m` (a triangle goes to the tile of its
    centroid; triangles are never cut, so every pixel sees the same triangle as untiled)."""
    m2w = np.asarray(model_to_world, dtype=np.float64)
    tiles = []
    for m in meshes:
        centres = m.mesh.triangles_center @ m2w[:3, :3].T + m2w[:3, 3]
        cells = np.floor(centres[:, :2] / tile_m).astype(np.int64)
        keys, inverse = np.unique(cells, axis=0, return_inverse=True)
        order = np.argsort(inverse.ravel(), kind="stable")
        bounds = np.searchsorted(inverse.ravel()[order], np.arange(len(keys) + 1))
        normals = m.mesh.vertex_normals if _has_texture(m.mesh) else None
        for k, (ix, iy) in enumerate(keys):
            faces = order[bounds[k] : bounds[k + 1]]
            sub = _face_subset(m.mesh, faces, normals)
            tiles.append(LabelledMesh(f"{m.name}@{ix:+05d}{iy:+05d}", sub, m.class_id))
    return tiles


def _face_subset(mesh, faces: np.ndarray, vertex_normals: np.ndarray | None):
    """The triangles `faces` of `mesh` as a mesh of their own. A texture's material (and image) is
    shared, not copied (trimesh's submesh copies it per piece: 1420 tiles of the full city took
    3.4 GB); vertex normals come from the whole mesh, so shading at tile borders is unchanged."""
    import trimesh

    used, inverse = np.unique(mesh.faces[faces], return_inverse=True)
    vis = mesh.visual
    kind = getattr(vis, "kind", None)
    if kind == "texture":
        visual = trimesh.visual.TextureVisuals(uv=vis.uv[used], material=vis.material)
    elif kind == "vertex":
        visual = trimesh.visual.ColorVisuals(vertex_colors=vis.vertex_colors[used])
    elif kind == "face":
        visual = trimesh.visual.ColorVisuals(face_colors=vis.face_colors[faces])
    else:
        visual = None
    sub = trimesh.Trimesh(
        vertices=mesh.vertices[used], faces=inverse.reshape(-1, 3), visual=visual, process=False
    )
    if vertex_normals is not None:
        sub.vertex_normals = vertex_normals[used]
    return sub


class TileCuller:
    """Which tiles a camera can see: a tile is drawn unless its world box lies wholly outside one side
    of the view frustum or wholly beyond the raster far plane (conservative: never drops a visible one)."""

    def __init__(self, boxes: np.ndarray, intrinsics: Intrinsics, far_m: float) -> None:
        self.boxes = boxes  # (T, 2, 3) world min/max corners
        ix = np.array(
            [[0, 0, 0], [0, 0, 1], [0, 1, 0], [0, 1, 1], [1, 0, 0], [1, 0, 1], [1, 1, 0], [1, 1, 1]]
        )
        self.corners = np.stack([boxes[:, ix[:, j], j] for j in range(3)], axis=-1)  # (T, 8, 3)
        self.far_m = far_m
        K_inv = np.linalg.inv(intrinsics.K)
        w, h = intrinsics.width, intrinsics.height
        rays = [K_inv @ np.array([u, v, 1.0]) for u, v in ((0, 0), (w, 0), (w, h), (0, h))]
        # inward normals of the four side planes through the camera centre (camera frame)
        self.side_normals = np.stack([np.cross(rays[i], rays[(i + 1) % 4]) for i in range(4)])

    def visible(self, cam_to_world: np.ndarray) -> np.ndarray:
        R, c = cam_to_world[:3, :3], cam_to_world[:3, 3]
        local = (self.corners - c) @ R  # (T, 8, 3) in the camera frame (OpenCV: z forward)
        outside_side = (local @ self.side_normals.T < 0).all(axis=1).any(axis=1)
        behind = (local[..., 2] <= 0).all(axis=1)
        nearest = np.clip(c, self.boxes[:, 0], self.boxes[:, 1])
        too_far = np.linalg.norm(nearest - c, axis=1) > self.far_m
        return ~(outside_side | behind | too_far)


def world_mesh(city: City, meshes: list[LabelledMesh]):
    """The meshes concatenated into one trimesh.Trimesh in world metres (None when there are none)."""
    import trimesh

    parts = []
    for m in meshes:
        g = trimesh.Trimesh(vertices=m.mesh.vertices, faces=m.mesh.faces, process=False)
        g.apply_transform(np.asarray(city.model_to_world, dtype=np.float64))
        parts.append(g)
    return trimesh.util.concatenate(parts) if parts else None


class CityRenderer:
    """Holds one city's scene on the GPU (or llvmpipe) and renders frames from OpenCV poses."""

    def __init__(self, city: City, config: RenderConfig, meshes: list[LabelledMesh] | None = None) -> None:
        self.city, self.config = city, config
        size = config.intrinsics
        self._offscreen, self.platform = make_offscreen(size.width, size.height, config.gl)
        import pyrender

        meshes = meshes if meshes is not None else load_city_meshes(city)
        self.triangles = sum(len(m.mesh.faces) for m in meshes)
        m2w = np.asarray(city.model_to_world, dtype=np.float64)
        self.tile_m = config.tile_size(self.triangles)
        if self.tile_m > 0:
            meshes = split_into_tiles(meshes, m2w, self.tile_m)
        self.scene = pyrender.Scene(bg_color=[*SKY_RGB, 1.0], ambient_light=[0.45, 0.45, 0.48])
        self.seg_node_map = {}
        boxes = []
        self._tile_meshes = []
        materials: dict[int, object] = {}  # one pyrender material (and texture upload) per trimesh one
        for i, m in enumerate(meshes):
            pm = _pyrender_mesh(pyrender, m.mesh, materials)
            # unique, ordered names: the backend draws nodes sorted by name (deterministic ties)
            node = self.scene.add(pm, name=f"{i:06d}-{m.name}", pose=m2w)
            self.seg_node_map[node] = [m.class_id] * 3  # an int always (city.geometry_class)
            if self.tile_m > 0:
                v = m.mesh.vertices @ m2w[:3, :3].T + m2w[:3, 3]
                boxes.append((v.min(axis=0), v.max(axis=0)))
                self._tile_meshes.append(pm)
        # daylight: a warm sun from the south-east, a cool fill from the opposite side
        self._sun = pyrender.DirectionalLight(color=list(DEFAULT_SUN_RGB), intensity=3.2)
        fill = pyrender.DirectionalLight(color=[0.8, 0.85, 1.0], intensity=1.0)
        self._sun_node = self.scene.add(
            self._sun, pose=_light_pose(DEFAULT_SUN_AZIMUTH_DEG, DEFAULT_SUN_ELEVATION_DEG)
        )
        self.scene.add(fill, pose=_light_pose(azimuth_deg=-45.0, elevation_deg=30.0))
        c = config
        zfar = c.far_m * RASTER_FAR_MARGIN if c.depth == "precise" else c.far_m
        k = c.intrinsics
        camera = pyrender.IntrinsicsCamera(k.fx, k.fy, k.cx, k.cy, znear=c.near_m, zfar=zfar)
        self._camera_node = self.scene.add(camera, pose=np.eye(4))
        self._culler = TileCuller(np.array(boxes), c.intrinsics, zfar) if boxes else None
        self.tiles_drawn: list[int] = []
        """tiles drawn per rendered frame (tiled meshes only)"""
        self.tiles = len(self._tile_meshes)
        """tiles the mesh was cut into (0: not tiled)"""
        self._pyrender = pyrender
        self.one_pass_labels = self._offscreen.labels_with_depth
        """labels drawn with the precise depth in one pass (EGL); else a label pass of their own"""
        self.one_pass = self._offscreen.one_pass_possible(self.scene, self.seg_node_map)
        from .offscreen import PatchError  # offscreen is loaded: make_offscreen chose the platform

        self._patch_error = PatchError
        """colour, precise depth and labels drawn in one pass with two render targets (EGL); else
        the colour pass and the depth + labels pass (the same bytes: tests/test_render_depth.py)"""
        self.gl_info = self._query_gl()

    def _query_gl(self) -> dict[str, str]:
        """Which OpenGL implementation renders (llvmpipe and an NVIDIA driver differ in the last bits)."""
        from OpenGL import GL

        platform = self._offscreen._platform
        platform.make_current()
        try:
            info = {
                k: GL.glGetString(v).decode()
                for k, v in (
                    ("vendor", GL.GL_VENDOR),
                    ("renderer", GL.GL_RENDERER),
                    ("version", GL.GL_VERSION),
                )
            }
        finally:
            platform.make_uncurrent()
        return {"platform": self.platform, **info}

    def render(self, cam_to_world: np.ndarray) -> RenderedFrame:
        """Render one frame from an OpenCV (4, 4) `cam_to_world` in world metres."""
        flags = self._pyrender.RenderFlags
        pose_gl = self.set_camera(cam_to_world)
        if self._culler is not None:
            visible = self._culler.visible(np.asarray(cam_to_world, dtype=np.float64))
            for pm, shown in zip(self._tile_meshes, visible, strict=True):
                pm.is_visible = bool(shown)
            self.tiles_drawn.append(int(visible.sum()))
        colour_flags = flags.FLAT if self.city.shading == "unlit" else flags.NONE
        off, seg = self._offscreen, None
        one_pass = None
        if self.config.depth == "precise" and self.one_pass:
            one_pass = self._render_all(pose_gl, colour_flags)
        if one_pass is not None:
            rgb, depth, seg = one_pass
        elif self.config.depth == "precise":
            rgb = off.render_color(self.scene, flags=colour_flags)
            if self.one_pass_labels:
                depth, seg = off.render_labelled_depth(self.scene, pose_gl, self.seg_node_map)
            else:
                depth = off.render_eye_depth(self.scene, pose_gl)
        else:
            rgb, depth = off.render(self.scene, flags=colour_flags)
        if seg is None:
            seg = off.render_color(self.scene, flags=flags.SEG, seg_node_map=self.seg_node_map)[..., 0]
        depth = np.ascontiguousarray(depth, dtype=np.float32)
        # 0 = no surface in [near, far]: the cut is made on the depth we report
        depth[(depth < self.config.near_m) | (depth > self.config.far_m)] = 0.0
        return RenderedFrame(
            rgb=np.ascontiguousarray(rgb), depth_m=depth, semantics=np.ascontiguousarray(seg)
        )

    def _render_all(self, pose_gl: np.ndarray, colour_flags):
        """The one-pass frame, or None (and the separate passes from now on) where pyrender's
        programs could not be patched for it: a pyrender other than the pinned one."""
        try:
            return self._offscreen.render_all(self.scene, pose_gl, self.seg_node_map, flags=colour_flags)
        except self._patch_error as exc:
            log.warning("one pass a frame is off (%s): colour, then depth and labels", exc)
            self.one_pass = False
            return None

    # the bare references the benchmarks time render() against: pyrender's own passes, this scene
    def set_camera(self, cam_to_world: np.ndarray) -> np.ndarray:
        """Move the camera to an OpenCV `cam_to_world`; returns the OpenGL pose."""
        pose_gl = opencv_to_opengl(cam_to_world)
        self.scene.set_pose(self._camera_node, pose_gl)
        return pose_gl

    def plain_pass(self, labels: bool = False) -> None:
        """pyrender's colour + 24-bit depth pass (and its label pass), nothing kept."""
        flags = self._pyrender.RenderFlags
        self._offscreen.render(self.scene, flags=flags.NONE)
        if labels:
            self._offscreen.render(self.scene, flags=flags.SEG, seg_node_map=self.seg_node_map)

    def eye_depth_pass(self, pose_gl: np.ndarray) -> None:
        """The precise depth pass alone (render()'s float32 eye-space z), nothing kept."""
        self._offscreen.render_eye_depth(self.scene, pose_gl)

    def set_sun(self, azimuth_deg: float, elevation_deg: float, rgb) -> None:
        """Move the sun (azimuth from +x towards +y, elevation above the horizon) and set its colour;
        the fill light stays. A look (look.py) sets this per trajectory."""
        self.scene.set_pose(self._sun_node, _light_pose(azimuth_deg, elevation_deg))
        self._sun.color = np.asarray(rgb, dtype=np.float64)

    def close(self) -> None:
        if self._offscreen is not None:
            self._offscreen.delete()
            self._offscreen = None

    def __enter__(self) -> CityRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _pyrender_mesh(pyrender, mesh, materials: dict[int, object]):
    """pyrender.Mesh of a trimesh; textured meshes that share a trimesh material (the tiles of one
    mesh) share one pyrender material, so its texture is uploaded once."""
    if not _has_texture(mesh):
        return pyrender.Mesh.from_trimesh(mesh, smooth=False)
    key = id(mesh.visual.material)
    if key not in materials:
        pm = pyrender.Mesh.from_trimesh(mesh, smooth=True)
        materials[key] = pm.primitives[0].material
        return pm
    # from_trimesh deep-copies a material it is given: hand it a bare one, then put the shared one in
    pm = pyrender.Mesh.from_trimesh(mesh, material=pyrender.MetallicRoughnessMaterial(), smooth=True)
    for primitive in pm.primitives:
        primitive.material = materials[key]
    return pm


def _has_texture(mesh) -> bool:
    return getattr(mesh.visual, "kind", None) == "texture"


def _light_pose(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Pose whose -z axis points along the light direction (from the sky towards the ground)."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    to_sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    z = to_sun
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = x, y, z
    return pose
