"""Benchmark group tiles: build-city --tiles on a round-trip tileset against bare trimesh
(+DracoPy), and build-city --earth-studio's fixed-pose triangulation against the bare pycolmap
calls."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from .common import bench_city, case, group, peak_rss_mb, run_one


def _tileset(name: str, work: Path) -> Path:
    """The round-trip tileset of tests/test_tiles.py (reconstruct/tiles_writer.py) of the `name` city."""
    from ..reconstruct.tiles_writer import write_tileset

    out = work / f"tiles-{name}"
    if (out / "tileset.json").exists():
        return out / "tileset.json"
    shutil.rmtree(out, ignore_errors=True)
    return write_tileset(bench_city(name, work), out)


@case("tiles")
def _case_tiles(name: str, work: Path) -> dict:
    """build-city --tiles on the round-trip tileset: walk, decode (b3dm, glb, Draco), place in ENU,
    label, write the city."""
    from ..executors import Execution
    from ..reconstruct.build_city import BuildCityConfig, BuildSources, build_city
    from ..reconstruct.tiles import TilesConfig

    tileset = _tileset(name, work)
    config = TilesConfig(center=(47.3769, 8.5417, 408.0), radius_m=5000.0)  # the writer's origin
    t0 = time.perf_counter()
    summary = build_city(
        work / f"tiles-city-{name}",
        BuildSources(tiles=tileset),
        BuildCityConfig(tiles=config),
        overwrite=True,
        execution=Execution(progress=False),
    )
    seconds = time.perf_counter() - t0
    tiles = summary.city.provenance["tileset"]["contents"]
    triangles = summary.city.provenance["tileset"]["triangles"]
    from ..reconstruct.tiles import load_tiles

    t0 = time.perf_counter()
    load_tiles(tileset, config, progress=False)
    load_seconds = time.perf_counter() - t0
    return {
        "tiles": tiles,
        "triangles": triangles,
        "seconds": seconds,
        "load_seconds": load_seconds,
        "peak_rss_mb": peak_rss_mb(),
    }


@case("bare-tiles")
def _case_bare_tiles(name: str, work: Path) -> dict:
    """The bare library calls on the same files: the glb bytes of each content handed to trimesh and
    its geometries placed by their node matrices (textures decoded), Draco decoded by DracoPy; no
    tree walk, no RTC or tile transforms, no ENU, no checks."""
    import io

    import trimesh

    from ..reconstruct.tiles import _b3dm, _glb_chunks, _write_glb, decode_draco

    tileset = _tileset(name, work)
    files = sorted(
        p for p in tileset.parent.rglob("*") if p.suffix in (".b3dm", ".glb") and "coarse" not in p.name
    )
    t0 = time.perf_counter()
    triangles = 0
    for path in files:
        data = path.read_bytes()
        glb = _b3dm(data, path)[0] if path.suffix == ".b3dm" else data
        doc, binary = decode_draco(*_glb_chunks(glb, path), path)
        scene = trimesh.load(
            io.BytesIO(_write_glb(doc, binary)), file_type="glb", force="scene", process=False
        )
        triangles += sum(len(g.faces) for g in scene.dump(concatenate=False))  # node matrices applied
    return {"files": len(files), "triangles": triangles, "seconds": time.perf_counter() - t0}


ES_ORIGIN = (47.3769, 8.5417, 408.0)


ES_FRAMES = 60  # over SEQUENCE_MIN_IMAGES: matched sequentially, as the bare reference is


def _earth_studio_footage(work: Path) -> tuple[Path, Path]:
    """(images, export): an aerial orbit of the tiny city (ES_FRAMES frames) and its export."""

    from PIL import Image

    from ..city import load_city
    from ..geo.geodesy import GeoPoint
    from ..reconstruct.earth_studio import write_export
    from ..render.camera import Intrinsics, PosedCamera
    from ..render.renderer import CityRenderer, RenderConfig
    from ..render.trajectory import orbit_poses

    root = work / "earth-studio"
    images, export = root / "images", root / "export.json"
    if export.exists():
        return images, export
    images.mkdir(parents=True, exist_ok=True)
    poses = orbit_poses(ES_FRAMES, radius_m=160.0, height_m=90.0, arc_deg=120.0)
    with CityRenderer(load_city(bench_city("tiny", work)), RenderConfig()) as r:
        for k, pose in enumerate(poses):
            Image.fromarray(r.render(pose).rgb).save(images / f"tour_{k:04d}.jpeg", quality=95)
    write_export(
        export, [PosedCamera.from_cam_to_world(Intrinsics(), p) for p in poses], GeoPoint(*ES_ORIGIN)
    )
    return images, export


@case("earth-studio")
def _case_earth_studio(name: str, work: Path) -> dict:
    """build-city --images --earth-studio --dense sparse: frames, features, matches, fixed-pose
    triangulation, city."""
    from ..reconstruct.build_city import BuildCityConfig, BuildSources, build_city
    from ..reconstruct.dense import DenseConfig

    images, export = _earth_studio_footage(work)
    out = work / "earth-studio-city"
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    summary = build_city(
        out,
        BuildSources(images=images, earth_studio=export),
        BuildCityConfig(dense=DenseConfig(method="sparse")),
    )
    seconds = time.perf_counter() - t0
    sfm = json.loads((out / "sfm" / "manifest.json").read_text())
    return {"seconds": seconds, "sfm": sfm, "lines": summary.notes, "peak_rss_mb": peak_rss_mb()}


@case("bare-earth-studio")
def _case_bare_earth_studio(name: str, work: Path) -> dict:
    """The bare pycolmap calls build-city makes on the same frames: extract (PINHOLE, fixed), match
    (sequential, overlap 10), triangulate at the given poses."""
    import pycolmap

    from ..geo.geodesy import GeoPoint
    from ..reconstruct.earth_studio import load_export

    images, export_path = _earth_studio_footage(work)
    export = load_export(export_path)
    cameras = export.cameras(GeoPoint(*ES_ORIGIN))
    names = sorted(p.name for p in images.iterdir())
    root = work / "earth-studio-bare"
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir()
    db = root / "database.db"
    t0 = time.perf_counter()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    i = export.intrinsics()
    reader.camera_params = ",".join(str(v) for v in (i.fx, i.fy, i.cx, i.cy))
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = 1024
    pycolmap.extract_features(
        db,
        images,
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap, pairing.quadratic_overlap = 10, False
    pycolmap.match_sequential(db, pairing_options=pairing, device=pycolmap.Device.cpu)
    from ..reconstruct.sfm import reconstruction_at_poses  # pycolmap's own objects, posed

    rec = reconstruction_at_poses(db, {n: cameras[k] for k, n in enumerate(names)})
    (root / "tri").mkdir()
    rec = pycolmap.triangulate_points(rec, db, images, root / "tri")
    return {"seconds": time.perf_counter() - t0, "points": rec.num_points3D()}


@group("tiles")
def _tiles_rows(work: Path) -> list[dict]:
    rows = []
    for name in ("tiny", "full"):
        t = run_one("tiles", name, work)
        bare = run_one("bare-tiles", name, work)
        rows.append(
            {
                "what": f"build-city --tiles, round-trip tileset of the {name} city ({t['tiles']} contents, "
                f"{t['triangles']} triangles, 2 of 4 Draco)",
                "figure": f"{t['tiles'] / t['load_seconds']:.1f} tiles/s, "
                f"{t['triangles'] / t['load_seconds'] / 1e3:.0f}k triangles/s loaded into ENU; "
                f"{t['seconds']:.1f} s to a city (with labels), peak RSS {t['peak_rss_mb']:.0f} MB",
                "reference": f"bare trimesh (+DracoPy) on the same content: {bare['seconds']:.2f} s",
                "ratio": t["load_seconds"] / bare["seconds"],
                "target": "close to 1: the walk, RTC, transforms and ENU in float64 cost little",
                "pipeline": t,
                "bare": bare,
            }
        )
    es = run_one("earth-studio", "tiny", work)
    bare = run_one("bare-earth-studio", "tiny", work)
    rows.append(
        {
            "what": f"build-city --images --earth-studio --dense sparse, {ES_FRAMES}-frame aerial orbit of "
            "the tiny city (frames, SIFT, sequential matching, fixed-pose triangulation, city)",
            "figure": f"{es['seconds']:.1f} s, {es['sfm']['points']} points at "
            f"{es['sfm']['mean_reprojection_error_px']:.2f} px, peak RSS {es['peak_rss_mb']:.0f} MB",
            "reference": f"the bare pycolmap calls (extract, match, triangulate): {bare['seconds']:.1f} s, "
            f"{bare['points']} points",
            "ratio": es["seconds"] / bare["seconds"],
            "target": "close to 1 (the sparse mesh, labels and city files on top)",
            "pipeline": es,
            "bare": bare,
        }
    )
    return rows
