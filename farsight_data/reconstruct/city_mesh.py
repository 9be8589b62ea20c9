"""The mesh stage of build-city for posed frames: dense and textured where the frames allow stereo
(dense.py per-view depth maps on the CPU, or pycolmap PatchMatch with CUDA; fused, Poisson-meshed,
cleaned; texture.py), else the Poisson mesh of the sparse points (coarse), with a warning; with a
water level, the plane where the frames see water (water.py), its faces appended last (class
ground). The result is cached in mesh_work/ under a key of the SfM stage's key and every setting
that shapes it."""

from __future__ import annotations

import logging
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from ..config import to_dict
from ..errors import FarsightError
from ..fileio import content_key, read_json, write_json_atomic
from ..geo.geodesy import GeoPoint
from .routes.footage import stage_done

log = logging.getLogger(__name__)


def reconstructed_mesh(out_dir, frames, config, execution, lines, similarity, scale_m_per_unit, origin):
    """(mesh in the model frame, description, shading, water faces appended last) of posed frames;
    reused when its key is unchanged."""
    import trimesh

    # the reconstruction's up, from the alignment: the sweep's ground and side plane families
    up_model = np.linalg.inv(similarity.matrix[:3, :3]) @ np.array([0.0, 0.0, 1.0])
    up_model = up_model / np.linalg.norm(up_model)
    water = None
    if config.water_level_m is not None:
        water = water_plane(config.water_level_m, origin, similarity, frames.views)
    work = out_dir / "mesh_work"
    method = _dense_method(config.dense.method)
    key = content_key(_identity(frames.sfm_key, config, method, up_model, scale_m_per_unit, water))
    cached = work / "reconstructed.glb"
    if stage_done(work / "stage.json", key) and cached.exists():
        meta = read_json(work / "stage.json", "mesh stage")
        lines.append("mesh: unchanged, reused")
        loaded = trimesh.load(cached, force="mesh", process=False)
        return loaded, meta["source"], meta["shading"], int(meta.get("water_faces", 0))
    (work / "stage.json").unlink(missing_ok=True)
    workspace = out_dir / "sfm" / "undistorted"
    dense_model, source, figures = None, "", None
    if method in ("sweep", "sgbm"):
        dense_model, source, figures = _dense_cpu(
            workspace, work, config, method, execution, lines, up_model, scale_m_per_unit, water
        )
    elif method == "patchmatch":
        from .mesh import dense_mesh

        dense_model = dense_mesh(workspace, work)
        source = "dense: pycolmap PatchMatch stereo + fusion + Poisson (CUDA)"
    water_faces = 0
    max_range = config.dense.max_range_m / scale_m_per_unit
    if dense_model is None:
        from .mesh import sparse_poisson_mesh

        model_mesh = sparse_poisson_mesh(frames.rec, work, reproducible=config.sfm.reproducible)
        source, shading = "Poisson of the sparse points (coarse; vertex colours)", "lit"
        if water is not None:
            model_mesh, water_faces = _add_water(model_mesh, water, workspace, max_range, lines, 0)
    else:
        if water is not None:
            dense_model, water_faces = _add_water(
                dense_model, water, workspace, max_range, lines, config.dense.fusion_min_pixels
            )
        model_mesh = _textured(dense_model, workspace, config, lines)
        source, shading = source + ", textured from the frames", "unlit"
    scene = trimesh.Scene()
    scene.add_geometry(model_mesh, geom_name="mesh", node_name="mesh")
    tmp = work / ".reconstructed.glb.tmp"
    scene.export(tmp, file_type="glb")
    tmp.replace(cached)
    if water_faces:
        source += ", with a water plane"
    meta = {"key": key, "source": source, "shading": shading, "water_faces": water_faces}
    if figures is not None:
        meta["dense"] = figures  # what the depth maps, fusion and meshing did (views, seconds)
    write_json_atomic(work / "stage.json", meta)
    return model_mesh, source, shading, water_faces


def _dense_method(method: str) -> str:
    if method == "auto":
        return "patchmatch" if _has_cuda() else "sweep"
    if method == "patchmatch" and not _has_cuda():
        raise FarsightError(
            "dense method patchmatch needs pycolmap built with CUDA (this one has none); use sweep"
        )
    return method


def _identity(sfm_key, config, method, up_model, scale_m_per_unit, water) -> dict:
    identity = {
        "sfm": sfm_key,
        "dense": to_dict(config.dense),
        "texture": to_dict(config.texture),
        "method": method,
    }
    if method == "sweep" and set(config.dense.sweep.families) != {"fronto"}:
        identity["up"] = [round(float(x), 9) for x in up_model]
    if method in ("sweep", "sgbm"):  # the far cut is in metres
        identity["scale_m_per_unit"] = round(float(scale_m_per_unit), 9)
    if water is not None:
        identity["water"] = [round(float(x), 9) for x in (*water.normal, water.offset, scale_m_per_unit)]
    return identity


def _dense_cpu(workspace, work, config, method, execution, lines, up_model, scale_m_per_unit, water):
    """(dense mesh or None where the frames allow no stereo, its description) on the CPU."""
    from .dense import TooLittleStereo, dense_mesh_cpu

    try:
        dense_model, report = dense_mesh_cpu(
            workspace,
            work,
            replace(config.dense, method=method),
            execution,
            config.sfm.reproducible,
            up_model,
            scale_m_per_unit,
            water,
        )
    except TooLittleStereo as exc:
        lines.append(f"  warning: no dense reconstruction ({exc}); using the sparse route")
        log.warning("no dense reconstruction: %s", exc)
        return None, "", None
    s = report.seconds
    lines.append(
        f"dense: {report.with_partner}/{report.views} views with depth maps "
        f"({report.computed} computed, {report.reused} reused), {report.fused_points} fused points, "
        f"{report.faces} faces (depth {s['depth']:.1f} s, fusion {s['fusion']:.1f} s, "
        f"mesh {s['mesh']:.1f} s)"
    )
    if report.reach:
        reach = np.array(list(report.reach.values())) * scale_m_per_unit
        lines.append(
            f"  depth maps good to 5% at one pixel of parallax out to {np.median(reach):.0f} m "
            f"(median over views; {reach.min():.0f}-{reach.max():.0f} m); "
            f"{report.beyond_range} fused points beyond {config.dense.max_range_m:g} m dropped"
            + (f", {report.under_water} under the water" if water is not None else "")
            + (
                f", {report.imprecise_points} too coarse for a camera that passes within "
                f"{config.dense.camera_clearance:g}x their depth uncertainty"
                if config.dense.camera_clearance > 0
                else ""
            )
        )
    if report.without_partner:
        shown = ", ".join(report.without_partner[:8])
        more = len(report.without_partner) - 8
        n = len(report.without_partner)
        lines.append(
            f"  note: no depth map for {n} {'view' if n == 1 else 'views'} without a stereo partner: "
            + shown
            + (f" and {more} more" if more > 0 else "")
        )
    what = "plane-sweep MVS" if method == "sweep" else "SGBM"
    figures = {k: v for k, v in asdict(report).items() if k != "reach"}
    return dense_model, f"dense: {what} depth maps (CPU) + COLMAP fusion + Poisson, cleaned", figures


def _textured(dense_model, workspace: Path, config, lines: list[str]):
    from .dense import load_workspace
    from .texture import texture_mesh

    views = load_workspace(workspace)[0]
    depth_dir = workspace / "stereo" / "depth_maps"
    model_mesh, info = texture_mesh(dense_model, views, workspace / "images", config.texture, depth_dir)
    lines.append(
        f"texture: {info['faces_seen']}/{info['faces']} faces from {info['views']} frames, "
        f"{info['atlas_px'][0]}x{info['atlas_px'][1]} atlas, exposure levelled across frames "
        f"(gains spread x{info['exposure_spread']:.2f})"
    )
    return model_mesh


def water_plane(level_m: float, origin: GeoPoint | None, similarity, views):
    """The model-frame plane of the water at `level_m` (the seeds' height datum), checked against
    the cameras: water above every camera is a mistake, not a sea."""
    from .water import WaterPlane

    z_world = level_m - (origin.alt if origin is not None else 0.0)
    cams = similarity.apply(np.array([v.centre for v in views.values()]))
    if z_world >= cams[:, 2].max():
        raise FarsightError(
            f"water level {level_m:g} m is above every camera (the highest is at "
            f"{cams[:, 2].max() + level_m - z_world:.1f} m in the same datum): give the water's height"
        )
    return WaterPlane.of_world_height(similarity.matrix, z_world)


def _add_water(model_mesh, water, workspace: Path, max_range: float, lines: list[str], min_views: int):
    """`model_mesh` with the water plane's faces appended last, and their count."""
    import trimesh
    from PIL import Image

    from .colmap_io import map_name, read_map
    from .dense import load_workspace
    from .water import water_surface

    views = load_workspace(workspace)[0]
    names = sorted(views)
    images = []
    for n in names:
        with Image.open(workspace / "images" / n) as im:
            images.append(np.asarray(im.convert("RGB")))
    maps = None
    if min_views:  # the dense route: faces over water need as many views as a fused point
        depth_dir = workspace / "stereo" / "depth_maps"
        maps = [
            read_map(depth_dir / map_name(n)) if (depth_dir / map_name(n)).exists() else None for n in names
        ]
    model_mesh, surface, report = water_surface(
        model_mesh, [views[n] for n in names], images, water, max_range, maps, min_views
    )
    if surface is None:
        lines.append("  warning: a water level was given, but no frame sees water at that height")
        return model_mesh, 0
    lines.append(
        f"water: {report.faces} faces on the plane at the given level "
        f"({report.seen_share:.0%} of the frames' pixels see it); {report.dropped} faces in front "
        "of the water that too few depth maps confirm dropped"
    )
    return trimesh.util.concatenate([model_mesh, surface]), report.faces


def _has_cuda() -> bool:
    import pycolmap

    return bool(getattr(pycolmap, "has_cuda", False))
