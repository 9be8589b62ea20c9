"""The mesh stage's fallbacks and labels: an imported mesh, the CUDA PatchMatch route, or a mesh of
the sparse points; and face labels. The dense CPU route is dense.py.

Sparse route (frames too few or too close for stereo): Poisson surface reconstruction
(pycolmap.poisson_meshing) of the sparse points, with normals from a PCA of each point's neighbours
oriented towards a camera that sees it, trimmed where point support is low. Quality is limited by
the sparse density: walls and the ground come out as blobby surfaces.

Labels: the per-surface heuristic of labels.py, the user's own (labels.user_labels), or
`labels="none"` (255 everywhere).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .. import semantics as sem
from ..errors import FarsightError

log = logging.getLogger(__name__)

CLASS_GEOMETRY = {
    sem.GROUND: "ground",
    sem.BUILDING: "building",
    sem.VEGETATION: "vegetation",
    sem.OBJECT: "object",
}


def load_mesh_file(path: Path):
    """One trimesh.Trimesh from any file trimesh loads (scene geometries concatenated, in order of
    their node names); `metadata["parts"]` lists (node name, face count) in that order."""
    import trimesh

    from ..untrusted import check_gltf_file, check_regular_file

    path = Path(path)
    check_regular_file(path, "mesh")

    try:
        check_gltf_file(path)  # lengths and URIs before trimesh reads anything
        loaded = trimesh.load(path, process=False)
    except FarsightError as exc:
        raise FarsightError(f"mesh does not load: {exc}") from None
    except Exception as exc:
        raise FarsightError(f"mesh {path} does not load: {exc}") from None
    parts_info = None
    if isinstance(loaded, trimesh.Scene):
        parts, parts_info = [], []
        for node in sorted(loaded.graph.nodes_geometry):
            transform, geom_name = loaded.graph[node]
            geom = loaded.geometry[geom_name]
            if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
                continue
            geom = geom.copy()
            geom.apply_transform(transform)
            parts.append(geom)
            parts_info.append((str(node), len(geom.faces)))
        if not parts:
            raise FarsightError(f"mesh {path} has no triangles")
        loaded = trimesh.util.concatenate(parts)
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise FarsightError(f"mesh {path} has no triangles")
    loaded.metadata["parts"] = parts_info or [(path.stem, len(loaded.faces))]
    return loaded


def _normals(points: np.ndarray, toward: np.ndarray, k: int = 16) -> np.ndarray:
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    _, idx = tree.query(points, k=min(k, len(points)))
    nbr = points[idx] - points[idx].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nbr, nbr)
    normals = np.linalg.eigh(cov)[1][:, :, 0]
    flip = np.einsum("ij,ij->i", normals, toward - points) < 0
    normals[flip] *= -1
    return normals


def _write_ply(path: Path, xyz: np.ndarray, normals: np.ndarray, rgb: np.ndarray) -> None:
    dtype = np.dtype(
        [
            ("x", "<f4"),
            ("y", "<f4"),
            ("z", "<f4"),
            ("nx", "<f4"),
            ("ny", "<f4"),
            ("nz", "<f4"),
            ("red", "u1"),
            ("green", "u1"),
            ("blue", "u1"),
        ]
    )
    data = np.empty(len(xyz), dtype)
    for i, c in enumerate("xyz"):
        data[c] = xyz[:, i]
        data["n" + c] = normals[:, i]
    data["red"], data["green"], data["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(xyz)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property float nx\nproperty float ny\nproperty float nz\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with open(path, "wb") as f:
        f.write(header.encode())
        f.write(data.tobytes())


def sparse_poisson_mesh(
    reconstruction, work_dir: Path, depth: int = 9, trim: float = 7.0, reproducible: bool = True
):
    """A Poisson mesh of the sparse points (model frame), with colours; see the module docstring."""
    from .dense import poisson_mesh

    pts = list(reconstruction.points3D.values())
    if len(pts) < 100:
        raise FarsightError(f"only {len(pts)} sparse points: too few for a mesh; give --mesh")
    xyz = np.array([p.xyz for p in pts])
    rgb = np.array([p.color for p in pts], dtype=np.uint8)
    centres = {i: im.projection_center() for i, im in reconstruction.images.items() if im.has_pose}
    toward = np.array([centres[p.track.elements[0].image_id] for p in pts])
    normals = _normals(xyz, toward)
    work_dir.mkdir(parents=True, exist_ok=True)
    ply_in, ply_out = work_dir / "sparse_points.ply", work_dir / "poisson.ply"
    _write_ply(ply_in, xyz, normals, rgb)
    try:
        mesh = poisson_mesh(ply_in, ply_out, depth, trim, reproducible)
    except FarsightError:
        raise FarsightError(
            "Poisson meshing of the sparse points produced an empty mesh; give --mesh"
        ) from None
    log.warning(
        "mesh from sparse points only: quality is limited; densify sfm/undistorted with an "
        "external tool and rerun with --mesh for better depth"
    )
    return mesh


def dense_mesh(workspace: Path, work_dir: Path):
    """CUDA only: pycolmap dense stereo (PatchMatch) in the undistorted workspace, fusion, Poisson.

    Not exercised on these CPU machines (pycolmap.has_cuda is False here); build-city calls it only
    when pycolmap reports CUDA. Its maps land in workspace/stereo like the CPU route's.
    """
    import pycolmap

    pycolmap.patch_match_stereo(workspace)
    fused = Path(workspace) / "stereo" / "fused.ply"
    pycolmap.stereo_fusion(fused, workspace, output_type="ply")
    work_dir.mkdir(parents=True, exist_ok=True)
    meshed = work_dir / "meshed-poisson.ply"
    pycolmap.poisson_meshing(fused, meshed)
    if not meshed.exists() or meshed.stat().st_size < 200:
        raise FarsightError("dense Poisson meshing produced an empty mesh; give --mesh")
    from .dense import load_mesh_ply

    return load_mesh_ply(meshed, "dense Poisson meshing (give --mesh)")


def face_labels(mesh_world, method: str = "heuristic", user=None, colours=None) -> np.ndarray:
    """(F,) uint8 class per face of a mesh in world metres (z up): the per-surface heuristic of
    labels.py, none (255), or the user's labels (per face, or per mesh part: labels.user_labels).
    colours: (F, 3) the faces' colours where the caller has them (face_colours of the textured
    mesh this one is the geometry of); None: read from mesh_world's own visuals."""
    from .labels import heuristic_labels

    n = len(mesh_world.faces)
    if user is not None:
        if isinstance(user, dict):
            out = np.full(n, sem.UNKNOWN, np.uint8)
            start = 0
            for name, count in mesh_world.metadata.get("parts", []):
                if name in user:
                    out[start : start + count] = user[name]
                start += count
            return out
        return np.asarray(user, np.uint8)
    if method == "none":
        return np.full(n, sem.UNKNOWN, np.uint8)
    return heuristic_labels(mesh_world, face_colours(mesh_world) if colours is None else colours)


def face_colours(mesh) -> np.ndarray:
    """(F, 3) uint8 colour per face: the texture at the centre of the face's UVs (one lookup per
    face: trimesh's to_color() took 2 GB on a 1.2M-face footage texture), else the face colours."""
    try:
        visual = mesh.visual
        if visual.kind == "texture":
            image = getattr(visual.material, "baseColorTexture", None) or getattr(
                visual.material, "image", None
            )
            if image is not None and visual.uv is not None:
                texture = np.asarray(image.convert("RGB"))
                h, w = texture.shape[:2]
                uv = visual.uv[mesh.faces].mean(axis=1)
                col = np.clip((uv[:, 0] * w).astype(np.int64), 0, w - 1)
                row = np.clip(((1.0 - uv[:, 1]) * h).astype(np.int64), 0, h - 1)  # v = 0 at the bottom
                return texture[row, col]
            return visual.to_color().face_colors[:, :3]
        return visual.face_colors[:, :3]
    except Exception:  # visuals that cannot be converted: treat as grey
        return np.full((len(mesh.faces), 3), 128, np.uint8)


def labelled_scene(mesh_model, labels: np.ndarray):
    """A trimesh.Scene with one geometry per class present (names from CLASS_GEOMETRY, or 'mesh')."""
    import trimesh

    scene = trimesh.Scene()
    classes = {}
    faces, vertices = np.asarray(mesh_model.faces), np.asarray(mesh_model.vertices)
    visual = mesh_model.visual
    uv = getattr(visual, "uv", None) if visual.kind == "texture" else None
    for c in sorted(set(labels.tolist())):
        name = CLASS_GEOMETRY.get(c, "mesh")
        # what Trimesh.submesh gives (vertices in np.unique's order, the same GLB bytes) without
        # its working copies: a 3.2M-face textured city (per-face vertices) took 1.1 GB more
        # through submesh, 0.4 GB this way, at the build's peak
        picked = labels == c
        used, inverse = np.unique(faces[picked], return_inverse=True)
        if uv is not None:
            # the classes share the mesh's texture (one image in the GLB, not a copy per class)
            part_visual = trimesh.visual.TextureVisuals(uv=uv[used], material=visual.material)
        else:
            part_visual = visual.face_subset(np.flatnonzero(picked))
        part = trimesh.Trimesh(
            vertices[used],
            inverse.reshape(-1, 3),
            visual=part_visual,
            process=False,
            metadata=dict(mesh_model.metadata),
        )
        scene.add_geometry(part, geom_name=name, node_name=name)
        classes[name] = int(c)
    return scene, classes
