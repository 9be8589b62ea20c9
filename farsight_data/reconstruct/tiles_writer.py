"""A city directory written as an OGC 3D Tiles tileset with every trap of the format in it: the
inverse of tiles.py, for the round-trip tests (tests/test_tiles.py, tests/test_hostile.py) and
`make bench`, as earth_studio.write_export is for Earth Studio exports.

ECEF; RTC_CENTER inline and as float32 at a byteOffset; y-up glb; a glTF node matrix; Draco; a
scaling tile transform on an external tileset; two REPLACE levels (a coarse root 3 m too high over
four quadrants); a b3dm padded after its glb; a 1.1 glb with CESIUM_RTC. `undo` writes one trap
wrong, to show that the round trip test depends on it.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from farsight_data.geo.geodesy import GeoPoint, enu_to_ecef

ORIGIN = GeoPoint(47.3769, 8.5417, 408.0)
Y_UP_INV = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])  # z-up -> y-up
TRAPS = ("column-major", "rtc", "rtc-float32", "y-up", "scale", "replace", "node-matrix")


def _h(m):
    return np.asarray(m, dtype=np.float64)


def _glb_bytes(
    meshes, node_matrix: np.ndarray | None, cesium_rtc=None, draco=False, node_undone=False
) -> bytes:
    """A glb of `meshes` (content-frame vertices); the first under `node_matrix` (its vertices are
    stored through the inverse, so the node matrix must be applied to read them)."""
    import trimesh

    scene = trimesh.Scene()
    for i, m in enumerate(meshes):
        m = m.copy()
        if i == 0 and node_matrix is not None:
            if not node_undone:
                m.apply_transform(np.linalg.inv(node_matrix))
            scene.add_geometry(m, geom_name=_name(m, i), node_name=_name(m, i), transform=node_matrix)
        else:
            scene.add_geometry(m, geom_name=_name(m, i), node_name=_name(m, i))
    glb = scene.export(file_type="glb")
    if cesium_rtc is None and not draco:
        return glb
    from farsight_data.reconstruct.tiles import _glb_chunks, _write_glb

    doc, binary = _glb_chunks(glb, Path("written.glb"))
    if cesium_rtc is not None:
        doc.setdefault("extensions", {})["CESIUM_RTC"] = {"center": [float(c) for c in cesium_rtc]}
        doc.setdefault("extensionsUsed", []).append("CESIUM_RTC")
    if draco:
        binary = _draco_everything(doc, bytearray(binary), scene)
    return _write_glb(doc, bytes(binary))


def _name(mesh, i: int) -> str:
    """The node name: the city geometry's (building_glass_0, ground_asphalt, ...) and an index."""
    return f"{mesh.metadata.get('name') or 'g'}-{i}"


def _draco_everything(doc, binary: bytearray, scene) -> bytes:
    """Replace every primitive's POSITION / TEXCOORD_0 / indices by one Draco buffer (lossless)."""
    import DracoPy

    names = [m["name"] for m in doc["meshes"]]
    for mesh_doc, name in zip(doc["meshes"], names, strict=True):
        g = scene.geometry[name]
        prim = mesh_doc["primitives"][0]
        uv = getattr(g.visual, "uv", None)
        kwargs = {"tex_coord": np.asarray(uv, np.float64)} if uv is not None else {}
        data = DracoPy.encode(
            np.asarray(g.vertices, np.float32),
            np.asarray(g.faces, np.uint32),
            quantization_bits=0,
            preserve_order=True,
            **kwargs,
        )
        binary.extend(b"\0" * (-len(binary) % 4))
        doc["bufferViews"].append({"buffer": 0, "byteOffset": len(binary), "byteLength": len(data)})
        binary.extend(data)
        attributes = {"POSITION": 0, **({"TEXCOORD_0": 1} if uv is not None else {})}
        for key in ("POSITION", "TEXCOORD_0"):
            if key in prim["attributes"]:
                doc["accessors"][prim["attributes"][key]].pop("bufferView", None)
        doc["accessors"][prim["indices"]].pop("bufferView", None)
        prim["extensions"] = {
            "KHR_draco_mesh_compression": {
                "bufferView": len(doc["bufferViews"]) - 1,
                "attributes": attributes,
            }
        }
    doc["extensionsUsed"] = sorted(set(doc.get("extensionsUsed", [])) | {"KHR_draco_mesh_compression"})
    doc["extensionsRequired"] = ["KHR_draco_mesh_compression"]
    doc["buffers"][0]["byteLength"] = len(binary)
    return bytes(binary)


def _b3dm(glb: bytes, rtc: np.ndarray | None, binary_rtc: bool, pad_after_glb: int = 8) -> bytes:
    if rtc is None:
        feature, fbin = {"BATCH_LENGTH": 0}, b""
    elif binary_rtc:
        feature, fbin = {"BATCH_LENGTH": 0, "RTC_CENTER": {"byteOffset": 0}}, np.asarray(rtc, "<f4").tobytes()
    else:
        feature, fbin = {"BATCH_LENGTH": 0, "RTC_CENTER": [float(c) for c in rtc]}, b""
    fjson = json.dumps(feature).encode()
    fjson += b" " * (-(28 + len(fjson)) % 8)
    fbin += b"\0" * (-len(fbin) % 8)
    body = fjson + fbin + glb + b"\0" * pad_after_glb  # padding after the glb: read the glb's own length
    return struct.pack("<4sIIIIII", b"b3dm", 1, 28 + len(body), len(fjson), len(fbin), 0, 0) + body


def _box(enu_points: np.ndarray, to_local: np.ndarray) -> dict:
    """A box bounding volume, in the tile's own frame, around ENU points."""
    lo, hi = enu_points.min(0) - 1, enu_points.max(0) + 1
    centre_enu, half = (lo + hi) / 2, (hi - lo) / 2
    corners = [centre_enu] + [centre_enu + half * e for e in np.eye(3)]
    local = (to_local[:3, :3] @ enu_to_ecef(np.array(corners), ORIGIN).T).T + to_local[:3, 3]
    axes = local[1:] - local[0]
    return {"box": [*local[0], *axes.ravel()]}


def _region(enu_points: np.ndarray) -> dict:
    from farsight_data.geo.geodesy import enu_to_geodetic

    lo, hi = enu_points.min(0) - 5, enu_points.max(0) + 5
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    geo = enu_to_geodetic(corners, ORIGIN)
    la, lo_ = np.radians(geo[:, 0]), np.radians(geo[:, 1])
    return {"region": [lo_.min(), la.min(), lo_.max(), la.max(), geo[:, 2].min() - 5, geo[:, 2].max() + 5]}


def write_tileset(city_dir: Path, out: Path, undo: str | None = None) -> Path:
    """The city as a 3D Tiles tileset in ECEF: a coarse root (the city 3 m too high, REPLACE) over
    four quadrant tiles; `undo` writes one trap wrong."""
    import trimesh

    out.mkdir(parents=True)
    scene = trimesh.load(city_dir / "mesh.glb", force="scene", process=False)
    parts = [g for g in scene.dump(concatenate=False) if len(g.faces)]
    enu_all = np.concatenate([p.vertices for p in parts])

    def content_frame(meshes_enu, tile_transform, rtc):
        """Meshes moved from ENU into a content's glTF frame under `tile_transform` and `rtc`."""
        to_local = (
            np.linalg.inv(tile_transform) if undo != "scale" else np.linalg.inv(_unscaled(tile_transform))
        )
        out_meshes = []
        for m in meshes_enu:
            m = m.copy()
            ecef = enu_to_ecef(np.asarray(m.vertices, np.float64), ORIGIN)
            local = ecef @ to_local[:3, :3].T + to_local[:3, 3]
            if rtc is not None and undo != "rtc":
                local = local - rtc
            if undo != "y-up":
                local = local @ Y_UP_INV[:3, :3].T
            m.vertices = local
            out_meshes.append(m)
        return out_meshes

    def transform_json(m):
        return list(m.T.ravel()) if undo != "column-major" else list(m.ravel())

    quadrant = _quadrants(parts)
    node = np.eye(4)
    node[:3, 3] = [12.0, -7.0, 3.0]
    children = []
    for q, meshes in enumerate(quadrant):
        pts = np.concatenate([m.vertices for m in meshes])
        centre_ecef = enu_to_ecef(pts.mean(0, keepdims=True), ORIGIN)[0]
        tile = {"geometricError": 0.0, "boundingVolume": _box(pts, np.eye(4))}
        if q == 0:  # b3dm, RTC_CENTER inline, glTF node matrix
            local = content_frame(meshes, np.eye(4), centre_ecef)
            (out / "q0.b3dm").write_bytes(
                _b3dm(_glb_bytes(local, node, node_undone=undo == "node-matrix"), centre_ecef, False)
            )
            tile["content"] = {"uri": "q0.b3dm"}
        elif q == 1:  # b3dm, Draco, RTC_CENTER float32 at a byteOffset
            rtc = centre_ecef.astype(np.float32).astype(np.float64) if undo != "rtc-float32" else centre_ecef
            local = content_frame(meshes, np.eye(4), rtc)
            (out / "q1.b3dm").write_bytes(_b3dm(_glb_bytes(local, None, draco=True), centre_ecef, True))
            tile["content"] = {"uri": "q1.b3dm"}
        elif q == 2:  # 1.1 glb with CESIUM_RTC, Draco
            local = content_frame(meshes, np.eye(4), centre_ecef)
            (out / "q2.glb").write_bytes(_glb_bytes(local, None, cesium_rtc=centre_ecef, draco=True))
            tile["content"] = {"uri": "q2.glb"}
        else:  # an external tileset whose root has a scaling transform
            scale = np.diag([2.0, 2.0, 2.0, 1.0])
            scale[:3, 3] = centre_ecef
            local = content_frame(meshes, scale, np.zeros(3))
            (out / "ext").mkdir()
            glb = _glb_bytes(local, None)
            (out / "ext" / "q3.b3dm").write_bytes(_b3dm(glb, np.zeros(3), False))
            ext_root = {
                "transform": transform_json(scale),
                "boundingVolume": _box(pts, np.linalg.inv(scale)),
                "geometricError": 0.0,
                "content": {"uri": "q3.b3dm"},
            }
            ext_doc = {"asset": {"version": "1.0"}, "geometricError": 0.0, "root": ext_root}
            (out / "ext" / "tileset.json").write_text(json.dumps(ext_doc))
            tile["content"] = {"uri": "ext/tileset.json"}
        children.append(tile)
    # the coarse level: the whole city 3 m too high; REPLACE must drop it for the children
    coarse = [p.copy() for p in parts]
    for m in coarse:
        m.vertices = m.vertices + [0.0, 0.0, 3.0]
    centre = enu_to_ecef(enu_all.mean(0, keepdims=True), ORIGIN)[0]
    glb = _glb_bytes(content_frame(coarse, np.eye(4), centre), None)
    (out / "coarse.b3dm").write_bytes(_b3dm(glb, centre, False))
    root = {
        "boundingVolume": _region(enu_all),
        "geometricError": 200.0,
        "refine": "REPLACE" if undo != "replace" else "ADD",
        "content": {"uri": "coarse.b3dm"},
        "children": children,
    }
    doc = {
        "asset": {"version": "1.0", "copyright": "test city (c) nobody"},
        "geometricError": 400.0,
        "root": root,
    }
    (out / "tileset.json").write_text(json.dumps(doc))
    return out / "tileset.json"


def _quadrants(parts) -> list[list]:
    """The city's meshes split into the four quadrants around the origin (by face centre), each
    piece named as its part (the class is in the name)."""
    quadrant: list[list] = [[] for _ in range(4)]
    for part in parts:
        c = part.triangles_center
        for q in range(4):
            keep = np.flatnonzero(((c[:, 0] >= 0) == bool(q & 1)) & ((c[:, 1] >= 0) == bool(q & 2)))
            if len(keep):
                sub = part.submesh([keep], append=True)
                sub.metadata["name"] = part.metadata.get("name", "")
                quadrant[q].append(sub)
    return quadrant


def _unscaled(m: np.ndarray) -> np.ndarray:
    u = m.copy()
    u[:3, :3] /= np.linalg.norm(m[:3, :3], axis=0)
    return u
