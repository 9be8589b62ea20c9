"""Where render-trajectory's frames are rendered: in this process, in worker processes, or on Ray.

Every executor runs the same `ShardRenderer`: it holds one city's scene (the mesh is loaded and
uploaded once per worker) and turns a `ShardJob` (one shard's poses) into that shard's tar bytes,
encoding PNG/EXR on a thread while the next frame renders. Workers never write files: the parent
process writes, hashes and records every shard, so the output is the same bytes whichever executor
rendered it, and a worker needs no access to the output directory (on a cluster, only to the city).
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import astuple, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..city import City, load_city
from ..dataset.shards import encode_sample, shard_bytes
from ..errors import FarsightError
from ..executors import cores_available, map_processes, ray_session
from ..semantics import CLASS_NAMES, SKY, UNKNOWN
from .camera import Intrinsics, PosedCamera
from .look import (
    DEFAULT_SUN_AZIMUTH_DEG,
    DEFAULT_SUN_ELEVATION_DEG,
    DEFAULT_SUN_RGB,
    Look,
    apply_look,
    ray_geometry,
)
from .pose_sources import camera_config
from .renderer import CityRenderer, LabelledMesh, RenderConfig, load_city_meshes

PHOTO_MISMATCH = 40.0
"""source frames: a pixel whose rendered (unlit texture) colour and photo colour, each averaged over
PHOTO_WINDOW x PHOTO_WINDOW pixels, differ by more than this (grey levels, mean over R, G, B) gets
depth 0 and label 255: the mesh does not show what the photo shows there (a moving car, a person,
a reconstruction error)"""
PHOTO_WINDOW = 7


@dataclass(frozen=True)
class ShardJob:
    """One shard's worth of frames: a run of consecutive samples of one pose set (a trajectory,
    the source frames, a poses file)."""

    name: str
    """shard file name (`<city>-<set>-<index>.tar`)"""
    pose_set: str
    """the pose set's name (a trajectory's `<from>-<to>`, `frames`, `poses`: the sample keys'
    middle part, and the samples' "trajectory" field)"""
    frames: tuple[int, ...]
    """each sample's index in its trajectory or pose set"""
    cameras: tuple[PosedCamera, ...]
    """one per frame, in world metres: its pose and intrinsics"""
    key_parts: tuple[str, ...] = ()
    """each sample key's last part (default: the frame index, 5 digits)"""
    photos: tuple[str | None, ...] = ()
    """per sample: the image whose pixels become the RGB (source frames); None: the render"""
    look: Look | None = None
    """the pose set's sun, sky and haze (look.py); None: the default rendering"""


@dataclass(frozen=True)
class ShardResult:
    name: str
    data: bytes
    """the finished tar"""
    samples: int
    gl_info: dict[str, str]
    pid: int
    """the process that rendered it"""


def sample_meta(
    city: City, trajectory: str, frame: int, pose: np.ndarray, rc: RenderConfig
) -> dict[str, Any]:
    return {
        "K": rc.intrinsics.K.tolist(),
        "cam_to_world": np.asarray(pose).tolist(),
        "width": rc.intrinsics.width,
        "height": rc.intrinsics.height,
        "near": rc.near_m,
        "far": rc.far_m,
        "city": city.name,
        "trajectory": trajectory,
        "frame_index": frame,
        "depth_type": "z",
        "depth_units": "m",
        "camera_convention": "opencv",
        "semantics_classes": {str(k): v for k, v in CLASS_NAMES.items()},
        "scale_m_per_unit": city.scale_m_per_unit,
        "alignment_residual_m": city.alignment_residual_m,
    }


def range_from_depth(depth_m: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """(H, W) distance from the camera centre along each pixel's ray; rays are (H, W, 3) with z = 1."""
    return (depth_m * np.linalg.norm(rays, axis=-1)).astype(np.float32)


ENCODE_AHEAD = 4
"""frames rendered ahead of their encoding (PNG/EXR on the encoder thread) before the render
thread waits: the arrays held are those of a few frames, whatever the shard size"""


class ShardRenderer:
    """One city's scene, ready to render shards (one per worker process or Ray actor)."""

    def __init__(
        self,
        city: City,
        render: RenderConfig,
        write_range: bool,
        meshes: list[LabelledMesh] | None = None,
    ) -> None:
        self.city, self.render_config, self.write_range = city, render, write_range
        self._meshes = meshes if meshes is not None else load_city_meshes(city)
        self._renderer_now: CityRenderer | None = None
        self._ray_cache: dict[Intrinsics, np.ndarray] = {}
        self._look_cache: dict[Intrinsics, tuple[np.ndarray, np.ndarray]] = {}
        self._encoder = ThreadPoolExecutor(max_workers=1)

    def _rays(self, intrinsics: Intrinsics) -> np.ndarray:
        if intrinsics not in self._ray_cache:
            self._ray_cache[intrinsics] = intrinsics.pixel_rays()
        return self._ray_cache[intrinsics]

    def _look_rays(self, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
        if intrinsics not in self._look_cache:
            self._look_cache[intrinsics] = ray_geometry(self._rays(intrinsics))
        return self._look_cache[intrinsics]

    def _renderer(self, intrinsics: Intrinsics) -> tuple[CityRenderer, RenderConfig]:
        """The renderer of one camera. One at a time: two pyrender EGL contexts in one process break
        each other when one is deleted (EGL_BAD_DISPLAY), so a new camera replaces the last one."""
        rc = camera_config(self.render_config, intrinsics)
        now = self._renderer_now
        if now is None or now.config != rc:
            if now is not None:
                now.close()
            self._renderer_now = now = CityRenderer(self.city, rc, self._meshes)
        return now, rc

    def render(self, job: ShardJob, on_frame=None) -> ShardResult:
        n = len(job.frames)
        key_parts = job.key_parts or tuple(f"{f:05d}" for f in job.frames)
        photos = job.photos or (None,) * n
        # samples grouped by intrinsics (one scene upload each), written in their own order
        order = sorted(range(n), key=lambda i: astuple(job.cameras[i].intrinsics))
        futures: dict[int, Any] = {}
        in_flight: list[Any] = []
        gl_info: dict[str, str] = {}
        for i in order:
            index, pose, photo = job.frames[i], job.cameras[i].cam_to_world, photos[i]
            renderer, rc = self._renderer(job.cameras[i].intrinsics)
            gl_info = renderer.gl_info
            look = job.look
            if look is None:
                renderer.set_sun(DEFAULT_SUN_AZIMUTH_DEG, DEFAULT_SUN_ELEVATION_DEG, DEFAULT_SUN_RGB)
            else:
                renderer.set_sun(look.sun_azimuth_deg, look.sun_elevation_deg, look.sun_rgb)
            frame = renderer.render(pose)
            meta = sample_meta(self.city, job.pose_set, index, pose, rc)
            rgb, depth, sem = frame.rgb, frame.depth_m, frame.semantics
            if photo is None:
                meta["rgb_source"] = "render"
                if look is not None:
                    rays = self._look_rays(rc.intrinsics)
                    rgb = apply_look(rgb, depth, sem == SKY, rays, pose, look, rc.far_m)
                    meta["look"] = look.to_json()
            else:
                rgb = _read_photo(photo, rc)
                mismatch = photo_mismatch(frame.rgb, rgb) & (depth > 0)
                depth = np.where(mismatch, np.float32(0), depth)
                sem = np.where(mismatch, np.uint8(UNKNOWN), sem)
                meta |= {
                    "rgb_source": "frame",
                    "frame": Path(photo).name,
                    "photometric_masked_px": int(mismatch.sum()),
                    "photometric_threshold": PHOTO_MISMATCH,
                    "no_surface_px": int((frame.depth_m == 0).sum()),
                }
            rng = range_from_depth(depth, self._rays(rc.intrinsics)) if self.write_range else None
            futures[i] = self._encoder.submit(encode_sample, rgb, depth, sem, meta, rng)
            in_flight.append(futures[i])
            if len(in_flight) > ENCODE_AHEAD:  # memory bounded: a few frames' arrays, not a shard's
                in_flight.pop(0).result()
            if on_frame is not None:
                on_frame()
        samples = [(f"{self.city.name}-{job.pose_set}-{key_parts[i]}", futures[i].result()) for i in range(n)]
        return ShardResult(job.name, shard_bytes(samples), len(samples), gl_info, os.getpid())

    def close(self) -> None:
        self._encoder.shutdown()
        if self._renderer_now is not None:
            self._renderer_now.close()
            self._renderer_now = None


def _read_photo(path: str, rc: RenderConfig) -> np.ndarray:
    from ..untrusted import open_image

    with open_image(path, str(path)) as im:
        rgb = np.asarray(im.convert("RGB"))
    size = rc.intrinsics
    if rgb.shape[:2] != (size.height, size.width):
        raise FarsightError(
            f"{path}: frame is {rgb.shape[1]}x{rgb.shape[0]}, its camera {size.width}x{size.height}"
        )
    return rgb


def photo_mismatch(rendered: np.ndarray, photo: np.ndarray) -> np.ndarray:
    """(H, W) bool: where the rendered colour and the photo disagree (see PHOTO_MISMATCH)."""
    from scipy import ndimage

    diff = rendered.astype(np.float32) - photo.astype(np.float32)
    size = (PHOTO_WINDOW, PHOTO_WINDOW, 1)
    local = np.abs(ndimage.uniform_filter(diff, size=size, mode="nearest")).mean(axis=2)
    return local > PHOTO_MISMATCH


def render_serial(
    city: City, meshes: list[LabelledMesh], render: RenderConfig, write_range: bool, jobs, on_frame
) -> Iterator[ShardResult]:
    """In this process, reusing the meshes the caller already loaded."""
    worker = ShardRenderer(city, render, write_range, meshes)
    try:
        for job in jobs:
            yield worker.render(job, on_frame)
    finally:
        worker.close()


# --- worker processes ---------------------------------------------------------------------------

_WORKER: ShardRenderer | None = None


def _init_worker(city_dir: str, render: RenderConfig, write_range: bool, lp_threads: int) -> None:
    # llvmpipe starts one raster thread per core in every process; with one process per core they
    # would fight over the cores, so each worker gets its share (a user's LP_NUM_THREADS wins).
    os.environ.setdefault("LP_NUM_THREADS", str(lp_threads))
    global _WORKER
    _WORKER = ShardRenderer(load_city(Path(city_dir)), render, write_range)


def _render_in_worker(job: ShardJob) -> ShardResult:
    assert _WORKER is not None, "worker not initialised"
    return _WORKER.render(job)


def render_processes(
    city_dir: Path, render: RenderConfig, write_range: bool, jobs: Sequence[ShardJob], workers: int
) -> Iterator[ShardResult]:
    """In `workers` fresh processes, each loading the city once; results come back as shards
    finish, in any order."""
    lp_threads = max(1, cores_available() // workers)
    return map_processes(
        _render_in_worker,
        jobs,
        workers,
        initializer=_init_worker,
        initargs=(str(city_dir), render, write_range, lp_threads),
        what="render worker",
    )


# --- Ray --------------------------------------------------------------------------------------------


class _RayShardActor:
    """A Ray actor holding one city's scene (wrapped with ray.remote in render_ray)."""

    def __init__(self, city_dir: str, render: RenderConfig, write_range: bool) -> None:
        os.environ.setdefault("LP_NUM_THREADS", "1")  # one actor per CPU
        self.worker = ShardRenderer(load_city(Path(city_dir)), render, write_range)

    def render(self, job: ShardJob) -> ShardResult:
        return self.worker.render(job)


def render_ray(
    city_dir: Path,
    render: RenderConfig,
    write_range: bool,
    jobs: Sequence[ShardJob],
    workers: int | None,
    address: str | None,
) -> Iterator[ShardResult]:
    """On a Ray cluster: `workers` actors (default: one per CPU of the cluster, at most one per shard),
    each keeping the city's mesh loaded. Uses the Ray session this process already has, else
    connects to `address` (or $RAY_ADDRESS), else starts a local one. The city directory must be
    readable at the same path on every node; shards come back through Ray's object store."""
    with ray_session(address) as ray:
        from ray.util import ActorPool

        if workers is None:
            workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        n_actors = max(1, min(workers, len(jobs)))
        actor_cls = ray.remote(num_cpus=1)(_RayShardActor)
        # "auto" is resolved on each node: a GPU node may have EGL where this one has only OSMesa
        actors = [
            actor_cls.remote(str(Path(city_dir).resolve()), render, write_range) for _ in range(n_actors)
        ]
        pool = ActorPool(actors)
        try:
            yield from pool.map_unordered(lambda actor, job: actor.render.remote(job), list(jobs))
        except ray.exceptions.RayActorError as exc:
            raise FarsightError(f"a Ray render actor failed: {exc}") from None
        finally:
            for actor in actors:
                ray.kill(actor)


def resolve_gl(render: RenderConfig) -> RenderConfig:
    """The render config with its OpenGL platform decided here (once, for local worker processes)."""
    from .backend import select_platform

    return replace(render, gl=select_platform(render.gl))
