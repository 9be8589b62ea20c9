"""OGC 3D Tiles (1.0 and 1.1) -> textured meshes in local ENU metres, for `farsight build-city --tiles`.

A tileset is a tree of tiles; each tile has a bounding volume, a `geometricError` (metres) and
optionally content (b3dm, glb/gltf; pnts point clouds are skipped) or an external tileset.json.
The walk (`plan_tileset`) keeps what lies within `radius_m` of the centre at the level of detail
the renderer can see, then `load_tiles` reads the chosen contents. The traps, each of which was
measured to move a loader's output by metres to thousands of kilometres (or to zeros):

- transforms are 4x4 COLUMN-MAJOR, may scale, and compose down the tree (external tilesets too);
- a content vertex v reaches the tileset frame as
  tile transforms x RTC translation x (y-up -> z-up: +90 degrees about x, unless
  `asset.gltfUpAxis` is "Z") x glTF node matrices x v;
- b3dm: a 28-byte header, a feature table whose `RTC_CENTER` is inline (doubles) or at a
  byteOffset in its binary body (float32 unless it says otherwise), a batch table, then a glb
  whose own header gives its length (a b3dm may pad after it); glb content (1.1) carries its
  centre in the `CESIUM_RTC` extension;
- `refine` is inherited from the parent; REPLACE swaps a tile for ALL of its visible children or
  none (a missing child file: stop at the finest level present, with a warning), ADD keeps it;
- Draco-compressed primitives (KHR_draco_mesh_compression) decode through DracoPy; without it
  trimesh silently returns all-zero vertices, so decoded vertices are checked for degeneracy;
- every coordinate stays float64 until it is local ENU (float32 ECEF loses 0.15 m median).

Tilesets are ECEF (EPSG:4978) unless `crs` names another CRS (pyproj); an ECEF tileset is
recognised by its coordinates lying near the WGS84 ellipsoid (heights -1 to +10 km), not by their
magnitude (Web Mercator coordinates are just as large). Every URI is resolved inside the tileset's
own folder (untrusted.resolve_inside): nothing is fetched from the network.
"""

from __future__ import annotations

import io
import json
import logging
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FarsightError
from ..geo.geodesy import GeoPoint, ecef_to_enu, ecef_to_geodetic, geodetic_to_ecef
from ..untrusted import array, number, read_glb_json, resolve_inside, table, text, vector

log = logging.getLogger(__name__)

Y_UP_TO_Z_UP = np.array([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])
"""+90 degrees about x: glTF's y-up content to the tileset's z-up frame"""
EARTH_SURFACE_HEIGHTS_M = (-1_000.0, 10_000.0)
"""ellipsoidal heights within which ECEF coordinates count as on the Earth's surface"""
B3DM_HEADER = struct.Struct("<4sIIIIII")
MAX_TILESET_DEPTH = 64
"""deepest tile, counted from the root through external tilesets (a chain of 600 of them once
overflowed Python's recursion)"""
MAX_TILES_VISITED = 200_000
"""most tiles a walk visits: external tilesets that share files (4 children, each naming the same
next level, 14 deep) are 4^14 visits from 15 files, a walk that never ends"""
MAX_TILE_BYTES = 1 << 30
"""largest tile content read (1 GB): a tile is read whole into memory"""
MAX_COORD_M = 1e9
"""largest coordinate of a bounding volume or transform (ECEF metres are at most ~6.4e6; a
projected CRS's are below 1e8)"""
REFUSED_EXTENSIONS = {
    "EXT_meshopt_compression": "meshopt compression is not supported yet",
    "KHR_meshopt_compression": "meshopt compression is not supported yet",
    "KHR_texture_basisu": "KTX2 (Basis Universal) textures are not supported; re-export with JPEG or PNG",
    "3DTILES_implicit_tiling": "implicit tiling (subtree files) is not supported yet",
}
DRACO = "KHR_draco_mesh_compression"
NODE_NAME = "node-name"
CLASS_WORDS = (
    # first match wins: objects before the ground words in their names ("street light")
    (4, ("object", "car", "vehicle", "truck", "bus", "pole", "sign", "light", "bench", "furniture")),
    (3, ("vegetation", "tree", "grass", "park", "forest", "plant", "bush", "hedge", "garden")),
    (2, ("building", "roof", "wall", "facade", "house", "tower", "bridge", "structure")),
    (1, ("ground", "terrain", "road", "street", "pavement", "sidewalk", "water", "river", "sea", "lake")),
    (0, ("sky",)),
)
"""keyword -> class id (semantics.py) for --classes-from values given as text"""
UNLABELLED = 255


def class_of_value(value) -> int:
    """Our class id for one property value: a class id itself, or text with a class keyword."""
    if isinstance(value, bool):
        return UNLABELLED
    if isinstance(value, int | float) and float(value).is_integer() and int(value) in range(5):
        return int(value)
    text = str(value).lower()
    for class_id, words in CLASS_WORDS:
        if any(w in text for w in words):
            return class_id
    return UNLABELLED


@dataclass(frozen=True)
class TilesConfig:
    center: tuple[float, ...]
    """lat, lon (degrees, WGS84) and optionally the ENU origin's ellipsoidal height (m); without
    one the origin is the ground under the centre"""
    radius_m: float
    """tiles whose bounding volume lies farther than this from the centre are left out"""
    max_error_m: float | None = None
    """refine while a tile's geometricError exceeds this (None: while it exceeds one pixel at the
    tile's distance from the viewpoints, i.e. distance / fy)"""
    crs: str | None = None
    """the tileset's CRS (e.g. "EPSG:2056") when it is not ECEF"""
    fy_px: float = 420.0
    """focal length of the renders, for the one-pixel rule"""
    classes_from: str | None = None
    """face classes from a b3dm batch-table property (per _BATCHID), or "node-name" (the glTF node
    or mesh name); values are our class ids or names matched by keyword (CLASS_WORDS); faces whose
    value matches nothing are labelled by the heuristic"""
    max_tiles: int = MAX_TILES_VISITED
    """most tiles the walk visits before it stops with an error (raise it for a huge tileset)"""

    def __post_init__(self) -> None:
        if not (isinstance(self.max_tiles, int) and self.max_tiles >= 1):
            raise FarsightError(f"max_tiles must be a positive integer, got {self.max_tiles!r}")
        if len(self.center) not in (2, 3):
            raise FarsightError.about("center", f"center must be LAT,LON or LAT,LON,ALT, got {self.center}")
        lat, lon = self.center[:2]
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise FarsightError.about("center", f"center {lat},{lon} is not a latitude and longitude")
        if not 0 < self.radius_m <= 1e6:
            raise FarsightError.about(
                "radius_m", f"radius_m must be > 0 and at most 1000 km, got {self.radius_m}"
            )
        if self.max_error_m is not None and not 0 < self.max_error_m < 1e9:
            raise FarsightError.about("max_error_m", f"max_error_m must be > 0, got {self.max_error_m}")


@dataclass
class ContentRef:
    """One content file chosen by the walk, with everything needed to place it."""

    path: Path
    transform: np.ndarray
    """(4, 4) float64: the tile transforms composed down the tree (tileset frame)"""
    gltf_up: str
    tile: str
    """where in the tree: e.g. root/0/2"""


@dataclass
class TilesetPlan:
    contents: list[ContentRef] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    copyright: list[str] = field(default_factory=list)
    tilesets: int = 0
    tiles_visited: int = 0
    skipped_point_clouds: int = 0


class _TilesetCRS:
    """The tileset's coordinates -> ECEF (identity for ECEF tilesets, pyproj for others)."""

    def __init__(self, crs: str | None):
        self.crs = crs
        self._transformer = None
        if crs is not None:
            from pyproj import CRS, Transformer
            from pyproj.exceptions import CRSError

            try:
                source = CRS.from_user_input(crs)
            except CRSError as exc:
                raise FarsightError.about("crs", f"crs {crs}: not a CRS pyproj knows ({exc})") from None
            self._transformer = Transformer.from_crs(source, "EPSG:4978", always_xy=True)

    def to_ecef(self, points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if self._transformer is None:
            return points
        x, y, z = self._transformer.transform(points[:, 0], points[:, 1], points[:, 2])
        return np.stack([x, y, z], axis=-1)


def _matrix(values: Any, where: str) -> np.ndarray:
    a = np.array(vector(values, 16, f"{where}: transform", -MAX_COORD_M, MAX_COORD_M))
    m = a.reshape(4, 4).T  # column-major
    if not np.allclose(m[3], [0, 0, 0, 1]):
        raise FarsightError(f"{where}: transform is not affine (column-major, last row 0 0 0 1)")
    return m


def _apply(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ m[:3, :3].T + m[:3, 3]


def _sphere_ecef(volume: dict, transform: np.ndarray, frame: _TilesetCRS, where: str):
    """(centre ECEF, radius m) bounding a tile's volume (box, region or sphere)."""
    volume = table(volume, f"{where}: boundingVolume")
    if "region" in volume:
        w, s, e, n, lo, hi = vector(volume["region"], 6, f"{where}: region", -1e7, 1e7)
        if not (
            -np.pi <= min(w, e) <= max(w, e) <= np.pi and -np.pi / 2 <= min(s, n) <= max(s, n) <= np.pi / 2
        ):
            raise FarsightError(f"{where}: region west, south, east, north must be radians on the Earth")
        lats = np.degrees(np.linspace(s, n, 5))
        lons = np.degrees(np.linspace(w, e, 5))
        la, lo_, h = np.meshgrid(lats, lons, [lo, hi], indexing="ij")
        pts = geodetic_to_ecef(la.ravel(), lo_.ravel(), h.ravel())
    elif "box" in volume:
        b = np.array(vector(volume["box"], 12, f"{where}: box bounding volume", -MAX_COORD_M, MAX_COORD_M))
        c, axes = b[:3], b[3:].reshape(3, 3)
        signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)
        pts = frame.to_ecef(_apply(transform, c + signs @ axes))
    elif "sphere" in volume:
        sp = np.array(
            vector(volume["sphere"], 4, f"{where}: sphere bounding volume", -MAX_COORD_M, MAX_COORD_M)
        )
        if sp[3] < 0:
            raise FarsightError(f"{where}: sphere bounding volume has a negative radius ({sp[3]:g})")
        scale = float(np.linalg.norm(transform[:3, :3], axis=0).max())
        centre = frame.to_ecef(_apply(transform, sp[None, :3]))[0]
        return _finite_sphere(centre, sp[3] * scale, where)
    else:
        raise FarsightError(f"{where}: boundingVolume needs a box, region or sphere")
    centre = pts.mean(0)
    return _finite_sphere(centre, float(np.linalg.norm(pts - centre, axis=1).max()), where)


def _finite_sphere(centre: np.ndarray, radius: float, where: str):
    """A bounding sphere whose centre and radius are numbers a walk can compare (finite values
    times a huge transform are not)."""
    if not (np.isfinite(centre).all() and np.isfinite(radius) and np.abs(centre).max() <= MAX_COORD_M):
        raise FarsightError(f"{where}: bounding volume is not within {MAX_COORD_M:g} m of the Earth's centre")
    return centre, radius


def _read_tileset(path: Path, what: str) -> dict:
    from ..untrusted import parse_json, read_text

    doc = parse_json(read_text(path, what), f"{path}: not a tileset:")
    if not isinstance(doc, dict) or not isinstance(doc.get("root"), dict):
        raise FarsightError(f"{path}: not a tileset (no root tile)")
    for key in ("extensionsRequired", "extensionsUsed"):
        for name in array(doc.get(key, []), f"{path}: field {key!r}", 1000):
            if name in REFUSED_EXTENSIONS:
                raise FarsightError(f"{path}: {REFUSED_EXTENSIONS[name]} ({name})")
    table(doc.get("asset") or {}, f"{path}: field 'asset'")
    return doc


def _contents(tile: dict) -> list[dict]:
    if "contents" in tile:  # 1.1: several contents per tile
        return [c for c in array(tile["contents"], "a tile's contents", 10_000) if isinstance(c, dict)]
    return [tile["content"]] if isinstance(tile.get("content"), dict) else []


def _uri(content: dict, where: str) -> str:
    uri = content.get("uri", content.get("url"))  # pre-1.0 tilesets say url
    if not isinstance(uri, str):
        raise FarsightError(f"{where}: content has no uri")
    return uri


def plan_tileset(
    path: Path,
    config: TilesConfig,
    origin: GeoPoint,
    viewpoints_enu: np.ndarray,
) -> TilesetPlan:
    """Walk the tileset from `path`: the contents to load, in tree order."""
    path = Path(path)
    walk = _Walk(path, config, origin, viewpoints_enu)
    plan = walk.plan
    contents, complete = walk.tileset(path, np.eye(4), "REPLACE", (), "--tiles")
    if not complete:  # a missing file that no coarser REPLACE level stands in for (walk absorbs those)
        missing = [w for w in plan.warnings if w.endswith("is missing")]
        raise FarsightError(missing[0] if missing else f"{path}: content files are missing")
    plan.contents = contents
    if not contents:
        raise FarsightError(
            f"{path}: no tile content within {config.radius_m:g} m of --center "
            f"{origin.lat:.6f},{origin.lon:.6f} (the centre is outside the tileset?)"
        )
    return plan


class _Walk:
    """One walk of a tileset tree: the plan it fills, each file read once."""

    def __init__(self, path: Path, config: TilesConfig, origin: GeoPoint, viewpoints_enu: np.ndarray):
        self.path, self.config, self.origin = path, config, origin
        self.frame = _TilesetCRS(config.crs)
        self.plan = TilesetPlan()
        self.views = np.asarray(viewpoints_enu, dtype=np.float64).reshape(-1, 3)
        self.docs: dict[Path, dict] = {}

    def needs_refinement(self, error: float, sphere) -> bool:
        if self.config.max_error_m is not None:
            return error > self.config.max_error_m
        c = ecef_to_enu(sphere[0][None], self.origin)[0]
        distance = max(float(np.min(np.linalg.norm(self.views[:, :2] - c[:2], axis=1))) - sphere[1], 1e-3)
        return error > distance / self.config.fy_px  # the error would span more than one pixel

    def visible(self, sphere) -> bool:
        """within the vertical cylinder of radius_m around the centre (heights do not cull)"""
        c = ecef_to_enu(sphere[0][None], self.origin)[0]
        return float(np.hypot(c[0], c[1])) - sphere[1] <= self.config.radius_m

    def tileset(
        self,
        ts_path: Path,
        parent: np.ndarray,
        refine: str,
        chain: tuple[Path, ...],
        where: str,
        depth: int = 0,
    ):
        real = ts_path.resolve()
        if real in chain:
            raise FarsightError(
                f"{ts_path}: external tilesets form a cycle ({' -> '.join(p.name for p in chain)})"
            )
        if real not in self.docs:  # a file named many times over is read once
            self.docs[real] = _read_tileset(ts_path, where)
        doc = self.docs[real]
        self.plan.tilesets += 1
        asset = doc.get("asset") or {}
        if asset.get("copyright"):
            self.plan.copyright.append(str(asset["copyright"]))
        up = text(str(asset.get("gltfUpAxis", "Y")), f"{ts_path}: asset.gltfUpAxis", 8).upper()
        if len(chain) == 0:
            _check_surface(doc["root"], self.frame, ts_path)
        return self.tile(
            doc["root"], ts_path.parent, parent, refine, up, (*chain, real), "root", ts_path, depth
        )

    def tile(self, tile, base, parent, refine, up, chain, tid, ts_path, depth=0):
        """(content refs of this subtree, whether every file it needs exists)"""
        if depth > MAX_TILESET_DEPTH:
            raise FarsightError(
                f"{ts_path}: tile tree deeper than {MAX_TILESET_DEPTH} (external tilesets included)"
            )
        where = f"{ts_path}: tile {tid}"
        self.plan.tiles_visited += 1
        if self.plan.tiles_visited > self.config.max_tiles:
            raise FarsightError.about(
                ("radius_m", "max_error_m"),
                f"{self.path}: more than {self.config.max_tiles:,} tiles to visit (external tilesets "
                "that name the same files many times over?); give a smaller radius_m or a coarser "
                "max_error_m",
            )
        transform = parent @ (_matrix(tile["transform"], where) if "transform" in tile else np.eye(4))
        if "implicitTiling" in tile or "3DTILES_implicit_tiling" in (tile.get("extensions") or {}):
            raise FarsightError(f"{where}: {REFUSED_EXTENSIONS['3DTILES_implicit_tiling']}")
        sphere = _sphere_ecef(tile.get("boundingVolume") or {}, transform, self.frame, where)
        if not self.visible(sphere):
            return [], True
        refine = str(tile.get("refine", refine)).upper()
        if refine not in ("ADD", "REPLACE"):
            raise FarsightError(f"{where}: refine must be ADD or REPLACE, got {refine!r}")
        own, complete = [], True
        for k, content in enumerate(_contents(tile)):
            uri = _uri(content, where)
            target = resolve_inside(base, uri.split("?")[0], f"{where}: content uri")
            if target.suffix.lower() == ".json":
                sub, ok = self.tileset(target, transform, refine, chain, where, depth + 1)
                own += sub
                complete &= ok
            elif not target.is_file():
                complete = False
                self.plan.warnings.append(f"{where}: content {uri} is missing")
            elif target.suffix.lower() == ".pnts":
                self.plan.skipped_point_clouds += 1
            else:
                own.append(ContentRef(target, transform, up, f"{tid}" + (f"#{k}" if k else "")))
        children = [
            c for c in array(tile.get("children") or [], f"{where}: children", 100_000) if isinstance(c, dict)
        ]
        error = number(tile.get("geometricError", 0.0), f"{where}: geometricError", 0.0, 1e12)
        if not children or not self.needs_refinement(error, sphere):
            return own, complete
        below, below_complete = [], True
        for i, child in enumerate(children):
            sub, ok = self.tile(child, base, transform, refine, up, chain, f"{tid}/{i}", ts_path, depth + 1)
            below += sub
            below_complete &= ok
        if refine == "ADD":
            return own + below, complete and below_complete
        if below_complete or not own:  # REPLACE: all children, or none
            return below, below_complete
        self.plan.warnings.append(f"{where}: a finer level is missing; kept this level (REPLACE all or none)")
        return own, complete


def _check_surface(root: dict, frame: _TilesetCRS, path: Path) -> None:
    """Without --crs a tileset must be ECEF: its root's box or sphere near the ellipsoid."""
    volume = table(root.get("boundingVolume") or {}, f"{path}: root boundingVolume")
    if "region" in volume:
        return  # regions are always WGS84: the contents are checked when they load
    transform = _matrix(root["transform"], f"{path}: root") if "transform" in root else np.eye(4)
    centre, _ = _sphere_ecef(volume, transform, frame, f"{path}: root")
    _check_heights(centre[None], frame, f"{path}: root bounding volume")


def _check_heights(points_ecef: np.ndarray, frame: _TilesetCRS, what: str) -> None:
    h = ecef_to_geodetic(points_ecef)[:, 2]
    lo, hi = EARTH_SURFACE_HEIGHTS_M
    if np.any(h < lo) or np.any(h > hi):
        where = "in ECEF (EPSG:4978)" if frame.crs is None else f"in {frame.crs}"
        raise FarsightError.about(
            "crs",
            f"{what}: coordinates {where} lie {float(np.median(h)) / 1000:.1f} km from the WGS84 "
            f"ellipsoid, not on the Earth's surface"
            + ("; if the tileset is in another CRS, give crs EPSG:N" if frame.crs is None else ""),
        )


# ----------------------------------------------------------------------------- content


def _b3dm(data: bytes, path: Path) -> tuple[bytes, np.ndarray | None, dict]:
    """(glb bytes, RTC centre or None, batch table JSON) of a b3dm file."""
    if len(data) < B3DM_HEADER.size or data[:4] != b"b3dm":
        raise FarsightError(f"{path}: not a b3dm file (no 'b3dm' header)")
    _, version, length, ft_json, ft_bin, bt_json, bt_bin = B3DM_HEADER.unpack_from(data)
    if version != 1:
        raise FarsightError(f"{path}: b3dm version {version}; only version 1 is read")
    if length > len(data):
        raise FarsightError(
            f"{path}: header declares {length} bytes but the file has {len(data)} (truncated)"
        )
    start = B3DM_HEADER.size
    glb_at = start + ft_json + ft_bin + bt_json + bt_bin
    if glb_at + 12 > length or ft_json > length:  # also catches the legacy 20/24-byte headers
        raise FarsightError(f"{path}: b3dm table lengths run past the file (legacy header or corrupt)")
    feature = _json_part(data[start : start + ft_json], path, "feature table")
    binary = data[start + ft_json : start + ft_json + ft_bin]
    batch = _json_part(
        data[start + ft_json + ft_bin : start + ft_json + ft_bin + bt_json], path, "batch table"
    )
    rtc = feature.get("RTC_CENTER")
    centre = None
    if isinstance(rtc, dict):
        dtype = "<f8" if str(rtc.get("componentType", "FLOAT")).upper() == "DOUBLE" else "<f4"
        offset = int(rtc.get("byteOffset", 0))
        if offset < 0 or offset + 3 * np.dtype(dtype).itemsize > len(binary):
            raise FarsightError(f"{path}: RTC_CENTER byteOffset {offset} outside the feature table")
        centre = np.frombuffer(binary, dtype, 3, offset).astype(np.float64)
    elif rtc is not None:
        centre = np.asarray(rtc, dtype=np.float64)
        if centre.shape != (3,):
            raise FarsightError(f"{path}: RTC_CENTER must be 3 numbers")
    glb = data[glb_at:length]
    (glb_length,) = struct.unpack_from("<I", glb, 8)
    if glb[:4] != b"glTF" or glb_length > len(glb):
        raise FarsightError(f"{path}: the embedded glb is truncated or missing")
    return glb[:glb_length], centre, batch


def _json_part(raw: bytes, path: Path, what: str) -> dict:
    text = raw.rstrip(b" \0")
    if not text:
        return {}
    from ..untrusted import parse_json

    value = parse_json(text, f"{path}: the {what}")
    return value if isinstance(value, dict) else {}


def _glb_chunks(glb: bytes, path: Path) -> tuple[dict, bytes]:
    doc = read_glb_json(path, glb)
    (json_len,) = struct.unpack_from("<I", glb, 12)
    at = 20 + json_len + (-json_len % 4)
    binary = b""
    if at + 8 <= len(glb):
        n, kind = struct.unpack_from("<II", glb, at)
        if kind == 0x004E4942:
            binary = glb[at + 8 : at + 8 + n]
    return doc, binary


def _write_glb(doc: dict, binary: bytes) -> bytes:
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    binary = binary + b"\0" * (-len(binary) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text
    if binary:
        body += struct.pack("<II", len(binary), 0x004E4942) + binary
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def decode_draco(doc: dict, binary: bytes, path: Path) -> tuple[dict, bytes]:
    """The glTF with every Draco primitive decoded into plain accessors (POSITION, TEXCOORD_0,
    indices), so that trimesh reads it; other Draco attributes are dropped."""
    prims = [
        p
        for m in doc.get("meshes") or []
        for p in m.get("primitives") or []
        if DRACO in (p.get("extensions") or {})
    ]
    if not prims:
        return doc, binary
    try:
        import DracoPy
    except ImportError:
        raise FarsightError(
            f"{path}: Draco-compressed meshes need DracoPy (pip install DracoPy); not loaded"
        ) from None
    doc = json.loads(json.dumps(doc))
    prims = [
        p for m in doc["meshes"] for p in m.get("primitives") or [] if DRACO in (p.get("extensions") or {})
    ]
    out = bytearray(binary)
    views, accessors = doc.setdefault("bufferViews", []), doc.setdefault("accessors", [])

    def add(array: np.ndarray, kind: str, component: int, target: int | None) -> int:
        out.extend(b"\0" * (-len(out) % 4))
        view = {"buffer": 0, "byteOffset": len(out), "byteLength": array.nbytes}
        if target is not None:
            view["target"] = target
        out.extend(array.tobytes())
        views.append(view)
        acc = {"bufferView": len(views) - 1, "componentType": component, "count": len(array), "type": kind}
        if kind == "VEC3":
            acc["min"], acc["max"] = array.min(0).tolist(), array.max(0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    for p in prims:
        ext = p["extensions"].pop(DRACO)
        view = doc["bufferViews"][ext["bufferView"]]
        start = int(view.get("byteOffset", 0))
        raw = binary[start : start + int(view["byteLength"])]
        try:
            mesh = DracoPy.decode(raw)
        except Exception as exc:  # DracoPy raises its own failure types
            raise FarsightError(f"{path}: a Draco primitive does not decode ({exc})") from None
        points = np.asarray(mesh.points, dtype=np.float32).reshape(-1, 3)
        faces = np.asarray(mesh.faces, dtype=np.uint32).reshape(-1)
        attributes = {"POSITION": add(points, "VEC3", 5126, 34962)}
        uv = getattr(mesh, "tex_coord", None)
        if "TEXCOORD_0" in ext.get("attributes", {}) and uv is not None and len(uv):
            attributes["TEXCOORD_0"] = add(np.asarray(uv, np.float32).reshape(-1, 2), "VEC2", 5126, 34962)
        p["attributes"] = attributes
        p["indices"] = add(faces, "SCALAR", 5125, 34963)
        if not p["extensions"]:
            del p["extensions"]
    for key in ("extensionsUsed", "extensionsRequired"):
        if key in doc:
            doc[key] = [e for e in doc[key] if e != DRACO]
    doc["buffers"] = doc.get("buffers") or [{}]
    doc["buffers"][0] = {"byteLength": len(out)}
    return doc, bytes(out)


def _content_meshes(ref: ContentRef) -> tuple[list, np.ndarray, dict]:
    """(trimesh geometries in the content's z-up tile frame before the tile transform, the matrix
    that takes them into the tileset frame, the b3dm batch table)."""
    import trimesh

    from ..untrusted import check_regular_file

    path = ref.path
    size = check_regular_file(path, "tile content")
    if size > MAX_TILE_BYTES:
        raise FarsightError(
            f"{path}: a tile of {size / 1e9:.1f} GB, over the {MAX_TILE_BYTES >> 30} GB read whole"
        )
    data = path.read_bytes()
    suffix = path.suffix.lower()
    centre, batch = None, {}
    if suffix == ".b3dm":
        glb, centre, batch = _b3dm(data, path)
    elif suffix == ".glb":
        glb = data
    elif suffix == ".gltf":
        from ..untrusted import check_gltf_file

        check_gltf_file(path)
        from ..untrusted import parse_json

        doc = parse_json(data, f"{path}: glTF")
        glb = None
    elif suffix in (".i3dm", ".cmpt"):
        raise FarsightError(f"{path}: {suffix[1:]} tiles (instanced / composite) are not supported yet")
    else:
        raise FarsightError(f"{path}: unknown tile content (not b3dm, glb or gltf)")
    if glb is not None:
        doc, binary = _glb_chunks(glb, path)
        for i, image in enumerate(doc.get("images") or []):
            if "uri" in image and not str(image["uri"]).startswith("data:"):
                resolve_inside(path.parent, image["uri"], f"{path}: images[{i}].uri")
        if any(b.get("uri") for b in doc.get("buffers") or []):
            raise FarsightError(f"{path}: a glb whose buffers are external files")
    for name in (doc.get("extensionsRequired") or []) + (doc.get("extensionsUsed") or []):
        if name in REFUSED_EXTENSIONS:
            raise FarsightError(f"{path}: {REFUSED_EXTENSIONS[name]} ({name})")
    for image in doc.get("images") or []:
        if image.get("mimeType") == "image/ktx2" or str(image.get("uri", "")).lower().endswith(".ktx2"):
            raise FarsightError(f"{path}: {REFUSED_EXTENSIONS['KHR_texture_basisu']}")
    rtc = (doc.get("extensions") or {}).get("CESIUM_RTC")
    if rtc is not None:
        centre = np.asarray(rtc.get("center"), dtype=np.float64)
        if centre.shape != (3,):
            raise FarsightError(f"{path}: CESIUM_RTC center must be 3 numbers")
    resolver = trimesh.resolvers.FilePathResolver(str(path.parent) + "/")
    try:
        if glb is not None:
            doc, binary = decode_draco(doc, binary, path)
            scene = trimesh.load(
                io.BytesIO(_write_glb(doc, binary)),
                file_type="glb",
                force="scene",
                process=False,
                resolver=resolver,
            )
        else:
            if any(
                DRACO in (p.get("extensions") or {}) for m in doc.get("meshes") or [] for p in m["primitives"]
            ):
                raise FarsightError(f"{path}: Draco in a .gltf (not .glb) tile is not supported yet")
            scene = trimesh.load(str(path), force="scene", process=False)
    except FarsightError:
        raise
    except Exception as exc:
        raise FarsightError(f"{path}: tile content does not load ({exc})") from None
    meshes = [g for g in scene.dump(concatenate=False) if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    for g in meshes:
        v = np.asarray(g.vertices)
        if len(v) and (not np.isfinite(v).all() or np.ptp(v, axis=0).max() == 0):
            raise FarsightError(
                f"{path}: decoded to degenerate vertices (all equal): a compression the reader did not undo"
            )
    to_tileset = ref.transform.copy()
    if centre is not None:
        to_tileset = to_tileset @ np.block(
            [[np.eye(3), centre[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]
        )
    if ref.gltf_up != "Z":
        to_tileset = to_tileset @ Y_UP_TO_Z_UP
    return meshes, to_tileset, batch


def _face_classes(mesh, batch: dict, prop: str, path: Path) -> np.ndarray:
    """(F,) class per face from --classes-from (UNLABELLED where the value names no class)."""
    n = len(mesh.faces)
    if prop == NODE_NAME:
        names = " ".join(str(mesh.metadata.get(k, "")) for k in ("node", "name"))
        return np.full(n, class_of_value(names), np.uint8)
    ids = mesh.vertex_attributes.get("_BATCHID")
    values = batch.get(prop)
    if ids is None or not isinstance(values, list):
        return np.full(n, UNLABELLED, np.uint8)
    per_batch = np.array([class_of_value(v) for v in values] + [UNLABELLED], np.uint8)
    face_ids = np.asarray(ids, dtype=np.float64).reshape(-1)[mesh.faces[:, 0]].astype(np.int64)
    face_ids[(face_ids < 0) | (face_ids >= len(values))] = len(values)
    return per_batch[face_ids]


@dataclass
class LoadedTiles:
    origin: GeoPoint
    meshes: list[tuple[str, Any]]
    """(name, trimesh.Trimesh in ENU metres, float64 until written) per content geometry"""
    plan: TilesetPlan
    triangles: int
    face_classes: np.ndarray | None = None
    """(F,) over all meshes in order: the --classes-from class per face (UNLABELLED: none)"""


def load_tiles(
    path: Path,
    config: TilesConfig,
    viewpoints_latlon: list[tuple[float, float]] | None = None,
    progress: bool | None = None,
) -> LoadedTiles:
    """The tileset's contents near `config.center` as meshes in the ENU frame at the centre."""
    path = Path(path)
    from tqdm import tqdm

    lat, lon = config.center[:2]
    probe = GeoPoint(lat, lon, config.center[2] if len(config.center) == 3 else 0.0)
    views = [(lat, lon)] + list(viewpoints_latlon or [])
    from ..geo.geodesy import geodetic_to_enu

    view_enu = geodetic_to_enu([v[0] for v in views], [v[1] for v in views], [probe.alt] * len(views), probe)
    plan = plan_tileset(path, config, probe, view_enu)
    frame = _TilesetCRS(config.crs)
    placed, classes = [], []
    for ref in tqdm(plan.contents, unit="tile", desc="3D Tiles", disable=progress is False or None):
        meshes, to_tileset, batch = _content_meshes(ref)
        if (
            config.classes_from
            and config.classes_from != NODE_NAME
            and batch
            and config.classes_from not in batch
        ):
            plan.warnings.append(f"{ref.path.name}: no batch-table property {config.classes_from!r}")
        for k, g in enumerate(meshes):
            ecef = frame.to_ecef(_apply(to_tileset, np.asarray(g.vertices, dtype=np.float64)))
            name = f"{ref.path.relative_to(path.parent).as_posix()}:{ref.tile}:{k}"
            placed.append((name, g, ecef))
            if config.classes_from:
                classes.append(_face_classes(g, batch, config.classes_from, ref.path))
    if not placed:
        raise FarsightError(f"{path}: the chosen tiles hold no triangles")
    sample = np.concatenate([e[:: max(1, len(e) // 200)] for _, _, e in placed])
    _check_heights(sample, frame, f"{path}: tile contents")
    origin = probe
    if len(config.center) == 2:
        origin = GeoPoint(lat, lon, _ground_height_ecef(placed, probe))
    out = []
    triangles = 0
    for name, mesh, ecef in placed:  # scene.dump gave copies: place them in ENU in place
        mesh.vertices = ecef_to_enu(ecef, origin)  # float64 all the way from the file's floats
        triangles += len(mesh.faces)
        out.append((name, mesh))
    face_classes = np.concatenate(classes) if classes else None
    return LoadedTiles(origin, out, plan, triangles, face_classes)


def _ground_height_ecef(placed, probe: GeoPoint) -> float:
    """Ellipsoidal height of the lowest surface near the centre's vertical (the ENU origin's)."""
    enu = np.concatenate([ecef_to_enu(e, probe) for _, _, e in placed])
    r = np.hypot(enu[:, 0], enu[:, 1])
    for radius in (25.0, 100.0, 400.0, np.inf):
        near = enu[r <= radius]
        if len(near):
            return float(probe.alt + np.percentile(near[:, 2], 2))
    return probe.alt
