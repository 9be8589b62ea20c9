"""The `farsight` command: a thin click layer over the stages (no heavy imports at module level)."""

from __future__ import annotations

import functools
import importlib
import logging
import math
import sys
from pathlib import Path

import click
from click.core import ParameterSource

from .errors import FarsightError


class _OneLineErrors(click.Group):
    """The command group: a usage error (an unknown option, a value of the wrong type) is one
    `error:` line and exit 2, like every other bad input, not click's usage block."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode, **extra)
        given = sys.argv[1:] if args is None else [str(a) for a in args]
        nul = next((a for a in given if "\x00" in a), None)
        if nul is not None:  # no path or name of ours holds one; the OS refuses it mid-run
            click.echo(f"error: argument {nul[:80]!r} holds a NUL byte", err=True)
            sys.exit(2)
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.exceptions.Abort:
            click.echo("error: aborted", err=True)
            sys.exit(1)
        except click.exceptions.NoArgsIsHelpError as exc:  # bare `farsight`: the help, as before
            click.echo(exc.ctx.get_help())
            sys.exit(0)
        except click.ClickException as exc:
            hint = f" (see '{exc.ctx.command_path} --help')" if getattr(exc, "ctx", None) else ""
            click.echo(f"error: {exc.format_message()}{hint}", err=True)
            sys.exit(exc.exit_code)
        sys.exit(rv if isinstance(rv, int) else 0)


class _Finite(click.ParamType):
    """A float option that is a finite number: NaN passes every `x < lo` check and inf every
    `lo < x`, so neither gets past the command line."""

    name = "number"

    def convert(self, value, param, ctx):
        if isinstance(value, float) and math.isfinite(value):
            return value
        try:
            number = float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not a number", param, ctx)
        if not math.isfinite(number):
            self.fail(f"must be a finite number, got {value!r}", param, ctx)
        return number


FINITE = _Finite()


def _numbers(text: str, option: str, form: str, counts: tuple[int, ...]) -> tuple[float, ...]:
    """Comma-separated finite numbers (LAT,LON[,ALT]), `counts` of them, or one error naming the
    option and the form."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) not in counts or not all(math.isfinite(v) for v in values):
        raise FarsightError(f"{option} must be {form}, got {text!r}")
    return values


def _user_errors(fn):
    """Turn FarsightError into one clear line on stderr and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except FarsightError as exc:
            click.echo(f"error: {_as_options(str(exc), exc.settings)}", err=True)
            sys.exit(2)

    return wrapper


def _as_options(message: str, settings: tuple[str, ...]) -> str:
    """`message` with each config setting it names (FarsightError.settings) written as the option of
    this command that sets it: a library error names "max_frames", the command line "--max-frames"."""
    import re

    ctx = click.get_current_context(silent=True)
    if not settings or ctx is None:
        return message
    flags = {p.name: max(p.opts, key=len) for p in ctx.command.params if isinstance(p, click.Option)}
    for setting in settings:
        if setting in flags:
            message = re.sub(rf"(?<![\w-]){re.escape(setting)}(?![\w-])", flags[setting], message)
    return message


_CONFIG_MODULES = {
    "ProceduralCityConfig": "render.procedural",
    "RenderConfig": "render.renderer",
    "RenderTrajectoryConfig": "render.render_trajectory",
    "Partition": "render.render_trajectory",
    "JitterConfig": "render.trajectory",
    "LookConfig": "render.look",
    "VerifyDepthConfig": "render.verify_depth",
    "FramesConfig": "reconstruct.frames",
    "SfmConfig": "reconstruct.sfm",
    "BuildCityConfig": "reconstruct.build_city",
    "Execution": "executors",
    "DenseConfig": "reconstruct.dense",
    "TextureConfig": "reconstruct.texture",
    "TrainConfig": "learn.train",
    "EvalConfig": "learn.evaluate",
}
"""the stage configs options take defaults from, and their modules (a fixed table: nothing from an
input is ever imported)"""


def _config_class(of: str) -> tuple[type, str]:
    """(the config class, the field name) of "CONFIG.FIELD" (a config of _CONFIG_MODULES)."""
    cls, _, name = of.partition(".")
    if cls not in _CONFIG_MODULES or not name:
        raise TypeError(f"{of!r}: give CONFIG.FIELD of a config in _CONFIG_MODULES")
    return getattr(importlib.import_module(f"farsight_data.{_CONFIG_MODULES[cls]}"), cls), name


class _FieldChoice(click.Choice):
    """The choices of a Literal config field (config.field_choices), read when click first needs
    them, so they are written once, in the config's type."""

    def __init__(self, of: str) -> None:
        self.of = of
        self._choices: tuple | None = None
        self.case_sensitive = True

    @property
    def choices(self) -> tuple:
        if self._choices is None:
            from .config import field_choices

            found = field_choices(*_config_class(self.of))
            if found is None:
                raise TypeError(f"{self.of} is not a Literal field: it has no choices")
            self._choices = found
        return self._choices

    @choices.setter
    def choices(self, value) -> None:
        self._choices = tuple(value)


class _ConfigDefault(click.Option):
    """An option derived from a stage config's field: its default (config.field_default), its
    choices where the field is a Literal (`_FieldChoice`) and, where the option gives no help of its
    own, the field's docstring (config.field_doc), so the config is the one place each is written.
    They are looked up only when click needs them (--help, or the command runs), so the CLI still
    imports no stage at start-up."""

    def __init__(self, *args, default_of: str, beyond_choices: str | None = None, **kwargs) -> None:
        self.beyond_choices = beyond_choices
        cls, _, name = default_of.partition(".")
        if cls not in _CONFIG_MODULES or not name:
            raise TypeError(f"default_of {default_of!r}: give CONFIG.FIELD of a config in _CONFIG_MODULES")
        self.default_of = (cls, name)
        kwargs.setdefault("show_default", True)
        super().__init__(*args, **kwargs)

    def get_default(self, ctx, call: bool = True):
        from .config import field_default

        return field_default(*_config_class(".".join(self.default_of)))

    def get_help_record(self, ctx):
        if not self.help:
            from .config import field_doc

            doc = field_doc(*_config_class(".".join(self.default_of)))
            self.help = doc[0].upper() + doc[1:] if doc else None
        return super().get_help_record(ctx)


def _default(of: str, beyond_choices: str | None = None) -> dict:
    """click.option keywords for the default of a config field, "TrainConfig.batch_size";
    `beyond_choices` says what else an option of a Literal field takes (so it is free text)."""
    return {"cls": _ConfigDefault, "default_of": of, "beyond_choices": beyond_choices}


def _choice(of: str) -> dict:
    """click.option keywords for a Literal config field: its default and its choices."""
    return {"cls": _ConfigDefault, "default_of": of, "type": _FieldChoice(of), "beyond_choices": None}


_CITY = "ProceduralCityConfig."
_RENDER = "RenderConfig."
_DATASET = "RenderTrajectoryConfig."
_RUN = "Execution."
_JITTER = "JitterConfig."
_TRAIN = "TrainConfig."
_SFM = "SfmConfig."
_BUILD = "BuildCityConfig."
_VERIFY = "VerifyDepthConfig."


def _echo(summary) -> None:
    """A stage's summary, one line at a time (every stage returns one with .lines())."""
    for line in summary.lines():
        click.echo(line)


@click.group(cls=_OneLineErrors, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="farsight-data")
@click.option("-v", "--verbose", is_flag=True, help="Log progress details.")
def main(verbose: bool) -> None:
    """FarSight data: long-range (to 1000 m) metric depth datasets from cities."""
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )


@main.command("procedural-city")
@click.option(
    "--out", "out_dir", required=True, type=click.Path(path_type=Path), help="City directory to write."
)
@click.option("--seed", type=int, help="Seed of the layout and textures.", **_default(_CITY + "seed"))
@click.option(
    "--style",
    help="Look and structure of the city.",
    **_choice(_CITY + "style"),
)
@click.option(
    "--size-m",
    type=FINITE,
    help="Side of the square city in metres (300: tiny).",
    **_default(_CITY + "size_m"),
)
@click.option(
    "--frames",
    type=int,
    help="Frames of each trajectory recorded in city.json.",
    **_default(_CITY + "frames"),
)
@click.option("--steps", "old_frames", type=int, hidden=True, help="Deprecated: --frames.")
@click.option(
    "--terrain-m",
    type=FINITE,
    help="Relief of rolling hills under the city, metres (0: flat); streets follow them.",
    **_default(_CITY + "terrain_m"),
)
@click.option(
    "--layout",
    **_choice(_CITY + "layout"),
    help="grid: one regular street grid (the paper's setup). varied: irregular blocks, wide and "
    "diagonal avenues, a river with bridges, plazas, gable roofs, towers to 300 m, and trajectories "
    "that turn a corner at the centre.",
)
@click.option("--overwrite", is_flag=True, help="Replace an existing directory.")
@_user_errors
def procedural_city(
    out_dir: Path,
    seed: int,
    style: str,
    size_m: float,
    frames: int,
    old_frames: int | None,
    terrain_m: float,
    layout: str,
    overwrite: bool,
) -> None:
    """Build a textured, labelled procedural city directory (mesh.glb + city.json)."""
    from .render.procedural import ProceduralCityConfig, generate_city

    given = click.get_current_context().get_parameter_source("frames") is not ParameterSource.DEFAULT
    frames = _renamed(frames if given else None, old_frames, "--steps", "--frames", frames)
    config = ProceduralCityConfig(
        style=style, size_m=size_m, seed=seed, frames=frames, terrain_m=terrain_m, layout=layout
    )
    _echo(generate_city(config, out_dir, overwrite))


@main.command("render-trajectory")
@click.option("--city", "city_dir", required=True, type=click.Path(path_type=Path), help="City directory.")
@click.option("--from", "start", help="Seed the trajectory starts at.")
@click.option("--to", "end", help="Seed the trajectory goes towards (not included).")
@click.option(
    "--via",
    multiple=True,
    help="Seed the trajectory passes through on the way, turning there (repeat, in order).",
)
@click.option("--all", "all_", is_flag=True, help="Render every trajectory listed in city.json.")
@click.option("--frames", type=int, help="Frames per trajectory (default: the city's, or 100).")
@click.option("--steps", "old_frames", type=int, hidden=True, help="Deprecated: --frames.")
@click.option("--height-m", type=FINITE, help="Camera height above the ground (default: the city's, or 1.7).")
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path), help="Dataset directory.")
@click.option(
    "--gl",
    help="Headless OpenGL platform (auto: EGL if it works, else OSMesa).",
    **_choice(_RENDER + "gl"),
)
@click.option(
    "--workers",
    type=int,
    help="Render processes (local) or actors (ray), each loading the city once "
    "[default: all cores / all cluster CPUs]; 1 renders in this process.",
)
@click.option(
    "--backend",
    help="Where to render: processes on this machine, or actors on a Ray cluster "
    "(pip install 'farsight-data[ray]').",
    **_choice(_RUN + "backend"),
)
@click.option("--ray-address", help="Ray cluster to join (default: $RAY_ADDRESS, else a new local one).")
@click.option(
    "--part", type=int, help="Render only part I of --parts (e.g. $SLURM_ARRAY_TASK_ID) [default: 0]."
)
@click.option(
    "--parts",
    type=int,
    help="Split the trajectories into K parts sharing --out; the last part to finish writes "
    "dataset.json [default: 1].",
)
@click.option("--shard-index", "old_part", type=int, hidden=True, help="Deprecated: --part.")
@click.option("--num-shards", "old_parts", type=int, hidden=True, help="Deprecated: --parts.")
@click.option(
    "--seed",
    type=int,
    help="Seed of the pose jitter, camera heights and looks.",
    **_default(_DATASET + "seed"),
)
@click.option(
    "--yaw-jitter-deg", type=FINITE, help="Std. dev. of heading jitter.", **_default(_JITTER + "yaw_deg")
)
@click.option(
    "--pitch-jitter-deg", type=FINITE, help="Std. dev. of pitch jitter.", **_default(_JITTER + "pitch_deg")
)
@click.option(
    "--height-range-m",
    type=(FINITE, FINITE),
    help="Camera height above the ground drawn per trajectory, log-uniform in LOW HIGH metres "
    "(e.g. 1.5 150: street level to drone) [default: the trajectory's --height-m].",
)
@click.option(
    "--climb",
    is_flag=True,
    **_default(_JITTER + "climb"),
    help="With --height-range-m: each trajectory climbs or descends between a height in the lowest "
    "third of the range and one in the highest third (every trajectory sees from the street and "
    "from above the roofs).",
)
@click.option(
    "--vary-light",
    is_flag=True,
    **_default("LookConfig.vary_light"),
    help="Draw the sun's direction and colour and the sky's gradient per trajectory.",
)
@click.option(
    "--haze-per-km",
    type=(FINITE, FINITE),
    **_default("LookConfig.haze_per_km"),
    help="Aerial perspective: extinction coefficient (1/km) drawn per trajectory in LOW HIGH; "
    "visibility is about 3.9 / beta. RGB only: depth and labels are unchanged.",
)
@click.option("--near-m", type=FINITE, help="Near clipping plane, metres.", **_default(_RENDER + "near_m"))
@click.option(
    "--far-m",
    type=FINITE,
    help="Far clipping plane, metres: nothing beyond has depth.",
    **_default(_RENDER + "far_m"),
)
@click.option(
    "--samples-per-shard", type=int, help="Samples per tar shard.", **_default(_DATASET + "samples_per_shard")
)
@click.option(
    "--tile-m",
    type=FINITE,
    help="Cut the mesh into square tiles of this side and draw only those a frame can see "
    "(0: never) [default: 500 m tiles for meshes of more than 2M triangles].",
)
@click.option(
    "--range/--no-range",
    "write_range",
    **_default(_DATASET + "write_range"),
    help="Also write range.exr (distance along the ray).",
)
@click.option(
    "--source-frames",
    is_flag=True,
    help="Render at every registered camera of a reconstructed city: the RGB is the real undistorted "
    "frame, depth and labels come from the mesh (instead of trajectories).",
)
@click.option(
    "--poses",
    "poses_file",
    type=click.Path(path_type=Path),
    help="Render at the cameras of a poses JSON file (cam_to_world, optional K) instead of trajectories.",
)
@click.option(
    "--max-frames",
    type=int,
    help="Most frames this run plans over all its trajectories: a guard before any pose is made "
    "(a city.json can ask for any number); raise it for a longer render.",
    **_default("Partition.max_frames"),
)
@click.option("--overwrite", is_flag=True, help="Discard an existing dataset at --out.")
@_user_errors
def render_trajectory(
    city_dir,
    start,
    end,
    via,
    all_,
    frames,
    old_frames,
    height_m,
    out_dir,
    gl,
    workers,
    backend,
    ray_address,
    part,
    parts,
    old_part,
    old_parts,
    seed,
    yaw_jitter_deg,
    pitch_jitter_deg,
    height_range_m,
    climb,
    vary_light,
    haze_per_km,
    near_m,
    far_m,
    samples_per_shard,
    tile_m,
    write_range,
    source_frames,
    poses_file,
    max_frames,
    overwrite,
) -> None:
    """Render RGB, metric depth and semantics along trajectories into WebDataset shards.

    Rerunning an interrupted render resumes it. However the work is split (--workers, --backend ray,
    --part/--parts), the result is byte-identical to an uninterrupted serial run.
    """
    from .city import load_city
    from .executors import Execution
    from .render.look import LookConfig
    from .render.render_trajectory import (
        Partition,
        PoseSource,
        RenderTrajectoryConfig,
        render_trajectories,
        resolve_trajectories,
    )
    from .render.renderer import RenderConfig
    from .render.trajectory import JitterConfig

    city = load_city(city_dir)
    frames = _renamed(frames, old_frames, "--steps", "--frames", None)
    source = None
    if source_frames or poses_file is not None:
        if all_ or start or end or frames is not None or height_m is not None:
            raise FarsightError("--source-frames and --poses take no --all/--from/--to/--frames/--height-m")
        source, specs = PoseSource(source_frames, poses_file), ()
    else:
        specs = resolve_trajectories(city, start, end, frames, height_m, all_, tuple(via))
    config = RenderTrajectoryConfig(
        render=RenderConfig(near_m=near_m, far_m=far_m, gl=gl, tile_m=tile_m),
        jitter=JitterConfig(
            yaw_deg=yaw_jitter_deg, pitch_deg=pitch_jitter_deg, height_m=height_range_m, climb=climb
        ),
        look=LookConfig(vary_light=vary_light, haze_per_km=haze_per_km),
        seed=seed,
        samples_per_shard=samples_per_shard,
        write_range=write_range,
    )
    part = _renamed(part, old_part, "--shard-index", "--part", 0)
    parts = _renamed(parts, old_parts, "--num-shards", "--parts", 1)
    execution = Execution(backend, workers, ray_address)
    summary = render_trajectories(
        city_dir,
        out_dir,
        specs,
        config,
        overwrite=overwrite,
        execution=execution,
        source=source,
        partition=Partition(part, parts, max_frames),
    )
    _echo(summary)


def _renamed(new, old, old_flag: str, new_flag: str, default):
    """The value of an option renamed this release: the new flag's, else the old one's (with a
    deprecation message on stderr), else the default. Both at once is an error."""
    if old is None:
        return default if new is None else new
    if new is not None:
        raise FarsightError(f"give {new_flag} only ({old_flag} is its old name)")
    click.echo(f"warning: {old_flag} is deprecated and goes in the next release; use {new_flag}", err=True)
    return old


@main.command("inspect")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--out", "out_png", type=click.Path(path_type=Path), help="Contact sheet PNG to write.")
@click.option("-n", "n_samples", default=6, show_default=True, help="Samples on the contact sheet.")
@_user_errors
def inspect(dataset: Path, out_png: Path | None, n_samples: int) -> None:
    """Print dataset statistics and write a contact sheet."""
    from .dataset.inspect import inspect_dataset

    stats = inspect_dataset(dataset, out_png, n_samples)
    click.echo(stats.text())
    if out_png:
        click.echo(f"contact sheet: {out_png}")


@main.command("build-city")
@click.option(
    "--video", type=click.Path(path_type=Path), help="A video of the city (Google Earth, drone, street)."
)
@click.option("--images", type=click.Path(path_type=Path), help="A folder of photographs of one camera.")
@click.option(
    "--mesh", type=click.Path(path_type=Path), help="An existing mesh in the reconstruction's frame."
)
@click.option(
    "--earth-studio",
    "earth_studio",
    type=click.Path(path_type=Path),
    help="The Google Earth Studio 3D camera export (JSON) of the footage: its cameras are used as "
    "they are (metric, on the map; --seeds become optional checks).",
)
@click.option(
    "--origin",
    "origin_text",
    help="--earth-studio: LAT,LON,ALT of a local export's origin track point (needed), or of the "
    "city's ENU origin for a global export (default: its first track point).",
)
@click.option(
    "--tiles",
    type=click.Path(path_type=Path),
    help="An OGC 3D Tiles tileset.json (1.0/1.1) you have the rights to: the city comes from it, "
    "already metric (give --center and --radius-m).",
)
@click.option("--center", help="--tiles: LAT,LON[,ALT] of the city's centre (ALT: the ENU origin's height).")
@click.option("--radius-m", type=FINITE, help="--tiles: keep tiles within this distance of --center.")
@click.option(
    "--max-error-m",
    type=FINITE,
    help="--tiles: refine while a tile's geometric error exceeds this (default: one pixel at its distance).",
)
@click.option(
    "--max-tiles",
    type=click.IntRange(min=1),
    help="--tiles: most tiles the walk visits before it stops with an error (default 200,000; raise "
    "it for a huge tileset).",
)
@click.option("--crs", help="--tiles: the tileset's CRS (e.g. EPSG:2056) when it is not ECEF.")
@click.option(
    "--classes-from",
    help="--tiles: face classes from a batch-table PROPERTY (class ids, or names such as building, "
    "tree, road) or 'node-name'; faces it does not name are labelled by the heuristic.",
)
@click.option(
    "--seeds",
    "seeds_path",
    type=click.Path(path_type=Path),
    help="city_seeds/<city>.toml: reference points with latitude/longitude (optional with --tiles).",
)
@click.option(
    "--out", "out_dir", required=True, type=click.Path(path_type=Path), help="City directory to write."
)
@click.option(
    "--fps",
    type=FINITE,
    help="Frames per second taken from the video.",
    **_default("FramesConfig.fps"),
)
@click.option("--max-frames", type=int, help="Stop after this many frames.")
@click.option(
    "--gps", "gps_csv", type=click.Path(path_type=Path), help="CSV of time_s,lat,lon,alt for the video."
)
@click.option(
    "--matcher",
    help="Which frame pairs SIFT features are matched between (auto: sequential for a video or a "
    "numbered image sequence, exhaustive for other image sets up to 100 images, retrieval above: a "
    "vocabulary tree trained on the images' own features, never downloaded).",
    **_choice(_SFM + "matcher"),
)
@click.option(
    "--retrieval-images",
    type=int,
    help="Retrieval matching and loop detection: each image is matched with this many retrieved images.",
    **_default(_SFM + "retrieval_images"),
)
@click.option(
    "--loop-detection/--no-loop-detection",
    help="Sequential matching also matches every 10th frame with the frames a vocabulary tree (trained "
    "on the footage) ranks first: for a path that comes back over what it filmed.",
    **_default(_SFM + "loop_detection"),
)
@click.option(
    "--mapper",
    help="pycolmap's mapper.",
    **_choice(_SFM + "mapper"),
)
@click.option(
    "--chunk-frames",
    type=int,
    help="Map a long video or numbered image sequence as overlapping chunks of this many frames, "
    "run in parallel by --workers / --backend ray, and merged by their shared frames into one "
    "bundle-adjusted model; --resume remaps only unfinished chunks. Default: one mapper over every "
    "frame. Measured on 2 cores: worth it from about 1000 frames, sooner with more workers "
    "(docs/architecture.md, build-city).",
)
@click.option(
    "--chunk-overlap",
    type=int,
    help="Frames each chunk shares with the next (at least 3).",
    **_default(_SFM + "chunk_overlap"),
)
@click.option(
    "--max-image-size", type=int, help="Longest image side for SIFT.", **_default(_SFM + "max_image_size")
)
@click.option(
    "--reproducible/--no-reproducible",
    help="The same frames give the same bytes: SfM's mapper and the Poisson meshing on one thread "
    "too (about 20% slower SfM on 2 cores, more on more cores). Without it every random draw is "
    "still seeded from --seed and two runs differ only by float noise in the multi-threaded solves.",
    **_default(_SFM + "reproducible"),
)
@click.option("--focal-px", type=FINITE, help="Known focal length in pixels (fixed); default: estimated.")
@click.option(
    "--fov-deg",
    type=FINITE,
    help="Known horizontal field of view in degrees, instead of --focal-px (a drone's or phone's "
    "spec sheet gives it). Straight forward footage leaves the focal length weakly determined: "
    "give one of the two when you know it.",
)
@click.option(
    "--up",
    help="How the reconstruction's up direction is found.",
    **_choice(_BUILD + "up"),
)
@click.option(
    "--labels",
    **_default(_BUILD + "labels", beyond_choices="a FILE of the user's own labels"),
    help="Semantic labels of the mesh faces: heuristic (one class per surface), none, or a FILE of "
    "your own for --mesh: class ids per face (.npy or text) or {part name: class id} (.json).",
)
@click.option(
    "--dense",
    "dense_method",
    **_choice("DenseConfig.method"),
    help="Mesh from dense stereo (auto: PatchMatch with CUDA, else the plane sweep on the CPU, "
    "which takes any camera motion; sgbm: rectified pairs, sideways motion only) or from the "
    "sparse points only.",
)
@click.option(
    "--stereo-size",
    type=int,
    help="Working size of dense stereo, the longer side in pixels (at most the frames'); default: "
    "the frames' own, capped at 1024 (Earth Studio's 1920x1080 is matched at 1024x576). The "
    "source-frame samples keep the frames' resolution.",
)
@click.option(
    "--water-level-m",
    type=FINITE,
    help="Height of still water the frames see (sea, river, lake), metres in the seeds' height datum "
    "(their alt; Earth Studio: ellipsoidal): a plane there fills the water as class ground, where "
    "moving water gave stereo nothing to match.",
)
@click.option(
    "--texture",
    "texture_method",
    **_choice("TextureConfig.method"),
    help="Dense meshes: texture atlas from the frames, or the fused points' colours.",
)
@click.option(
    "--workers", type=int, help="Processes for SfM chunks and per-view depth maps (default: all cores)."
)
@click.option(
    "--backend",
    **_choice("Execution.backend"),
    help="Run SfM chunks and per-view depth maps here or as Ray tasks (the city folder on a shared path).",
)
@click.option("--ray-address", help="Ray cluster for --backend ray (default: $RAY_ADDRESS or local).")
@click.option("--seed", type=int, help="Seed of pycolmap and RANSAC.", **_default(_SFM + "seed"))
@click.option(
    "--resume/--overwrite",
    default=True,
    show_default=True,
    help="Reuse finished stages whose inputs are unchanged, or start again.",
)
@_user_errors
def build_city(
    video,
    images,
    mesh,
    earth_studio,
    origin_text,
    tiles,
    center,
    radius_m,
    max_error_m,
    max_tiles,
    crs,
    classes_from,
    seeds_path,
    out_dir,
    fps,
    max_frames,
    gps_csv,
    matcher,
    retrieval_images,
    loop_detection,
    mapper,
    chunk_frames,
    chunk_overlap,
    max_image_size,
    reproducible,
    focal_px,
    fov_deg,
    up,
    labels,
    dense_method,
    stereo_size,
    water_level_m,
    texture_method,
    workers,
    backend,
    ray_address,
    seed,
    resume,
) -> None:
    """Build a metric city directory: from a video or image folder and seeds (or an Earth Studio
    camera export), from a mesh and seeds, or from a 3D Tiles tileset."""
    from .executors import Execution
    from .geo.align import AlignConfig
    from .reconstruct.build_city import BuildCityConfig, BuildSources
    from .reconstruct.build_city import build_city as run
    from .reconstruct.dense import DenseConfig
    from .reconstruct.frames import FramesConfig
    from .reconstruct.sfm import SfmConfig
    from .reconstruct.sweep import SweepConfig
    from .reconstruct.texture import TextureConfig

    if workers is not None and workers < 1:
        raise FarsightError(f"--workers must be >= 1, got {workers}")
    tiles_config = None
    if tiles is not None:
        tiles_config = _tiles_config(center, radius_m, max_error_m, max_tiles, crs, classes_from)
    elif any(v is not None for v in (center, radius_m, crs, max_error_m, max_tiles, classes_from)):
        raise FarsightError(
            "--center, --radius-m, --max-error-m, --max-tiles, --crs and --classes-from go with --tiles"
        )
    origin = None
    if origin_text is not None:
        from .geo.geodesy import GeoPoint

        origin = GeoPoint(*_numbers(origin_text, "--origin", "LAT,LON,ALT (degrees, degrees, metres)", (3,)))
    labels_file = None
    if labels not in ("heuristic", "none"):
        labels_file, labels = Path(labels), "file"
    sources = BuildSources(seeds_path, video, images, mesh, gps_csv, earth_studio, origin, tiles)

    config = BuildCityConfig(
        frames=FramesConfig(fps=fps, max_frames=max_frames),
        sfm=SfmConfig(
            matcher=matcher,
            retrieval_images=retrieval_images,
            loop_detection=loop_detection,
            mapper=mapper,
            chunk_frames=chunk_frames,
            chunk_overlap=chunk_overlap,
            max_image_size=max_image_size,
            focal_px=focal_px,
            fov_deg=fov_deg,
            seed=seed,
            reproducible=reproducible,
        ),
        align=AlignConfig(seed=seed),
        up=up,
        labels=labels,
        labels_file=labels_file,
        dense=DenseConfig(method=dense_method, sweep=SweepConfig(max_size=stereo_size)),
        texture=TextureConfig(method=texture_method),
        water_level_m=water_level_m,
        tiles=tiles_config,
    )
    execution = Execution(backend=backend, workers=workers, ray_address=ray_address)
    _echo(run(out_dir, sources, config, overwrite=not resume, execution=execution))


def _tiles_config(center, radius_m, max_error_m, max_tiles, crs, classes_from):
    from .reconstruct.tiles import TilesConfig

    if center is None or radius_m is None:
        raise FarsightError("--tiles needs --center LAT,LON and --radius-m")
    centre = _numbers(center, "--center", "LAT,LON[,ALT] (degrees, degrees, metres)", (2, 3))
    budget = {} if max_tiles is None else {"max_tiles": max_tiles}
    return TilesConfig(
        center=centre,
        radius_m=radius_m,
        max_error_m=max_error_m,
        crs=crs,
        classes_from=classes_from,
        **budget,
    )


def _without_option(argv: list[str], name: str) -> list[str]:
    """argv without `name VALUE` / `name=VALUE`."""
    out, skip = [], False
    for i, arg in enumerate(argv):
        if skip:
            skip = False
        elif arg == name:
            skip = i + 1 < len(argv)
        elif not arg.startswith(name + "="):
            out.append(arg)
    return out


@main.command("train")
@click.option("--model", "model_name", help="Registered model (see --list).")
@click.option(
    "--data", "data_dirs", multiple=True, type=click.Path(path_type=Path), help="Dataset directory (repeat)."
)
@click.option("--out", "out_dir", type=click.Path(path_type=Path), help="Run directory.")
@click.option("--list", "list_models", is_flag=True, help="List the registered models and their settings.")
@click.option(
    "--split", type=str, help="random:F, city:NAME, keys:FILE or all.", **_default(_TRAIN + "split")
)
@click.option(
    "--width", type=int, help="Training width (with --height; default: the model's native size, --list)."
)
@click.option("--height", type=int, help="Training height (with --width).")
@click.option("--batch-size", type=int, help="Samples per optimiser step.", **_default(_TRAIN + "batch_size"))
@click.option("--max-steps", type=int, help="Stop after this many steps (default: --epochs).")
@click.option("--epochs", type=int, help="Passes over the training split.", **_default(_TRAIN + "epochs"))
@click.option("--lr", type=FINITE, help="Learning rate (default: the model's).")
@click.option("--seed", type=int, help="Seed of the weights, batches and flips.", **_default(_TRAIN + "seed"))
@click.option("--device", **_choice(_TRAIN + "device"))
@click.option(
    "--checkpoint-every",
    type=int,
    help="Optimiser steps between checkpoints.",
    **_default(_TRAIN + "checkpoint_every"),
)
@click.option(
    "--set", "overrides", multiple=True, help='Model setting KEY=VALUE (JSON value), e.g. --set bins="log".'
)
@click.option(
    "--depth-source",
    type=click.Choice(["gt", "run"]),
    help="seg: the depth its consistency loss follows: the ground truth, or a trained depth run's "
    "predictions (--depth-run). Default gt.",
)
@click.option(
    "--depth-run",
    type=click.Path(path_type=Path),
    help="seg: a trained depth model's run directory (frozen); implies --depth-source run.",
)
@click.option("--no-augment", is_flag=True, help="No horizontal flips.")
@click.option(
    "--stages", default="", help="Stage-wise models: stages in order, e.g. channels,semantic,stack,all."
)
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last checkpoint.")
@click.option(
    "--nproc",
    default=1,
    show_default=True,
    help="Data-parallel processes on this machine (runs torchrun; --batch-size is the global batch). "
    "For several machines run torchrun yourself: torchrun ... -m farsight_data.cli train ...",
)
@_user_errors
def train_cmd(
    model_name,
    data_dirs,
    out_dir,
    list_models,
    split,
    width,
    height,
    batch_size,
    max_steps,
    epochs,
    lr,
    seed,
    device,
    checkpoint_every,
    overrides,
    depth_source,
    depth_run,
    no_augment,
    stages,
    resume,
    nproc,
) -> None:
    """Train a registered depth model on dataset shards."""
    import dataclasses
    import json
    import os
    import subprocess

    from . import models

    if list_models:
        for name in models.names():
            cfg = models.config_class(name)
            fields = ", ".join(f"{f.name}={f.default!r}" for f in dataclasses.fields(cfg))
            w, h = models.native_size(name)
            click.echo(f"{name} (native {w}x{h}): {fields}")
        return
    if not model_name or not data_dirs or not out_dir:
        raise FarsightError("give --model, --data and --out (or --list)")
    model_config = {}
    for item in overrides:
        key, eq, value = item.partition("=")
        if not eq:
            raise FarsightError(f"--set {item!r}: use KEY=VALUE")
        try:
            model_config[key] = json.loads(value)
        except json.JSONDecodeError:
            model_config[key] = value
    if depth_source is not None or depth_run is not None:
        fields = {f.name for f in dataclasses.fields(models.config_class(model_name))}
        if "depth_source" not in fields:
            raise FarsightError(
                f"--depth-source and --depth-run are seg settings; model {model_name} has none"
            )
        model_config["depth_source"] = depth_source or "run"  # SegConfig checks the pair
        if depth_run is not None:
            model_config["depth_run"] = str(depth_run)
    if nproc < 1:
        raise FarsightError(f"--nproc must be >= 1, got {nproc}")
    if nproc > 1 and int(os.environ.get("WORLD_SIZE", "1")) == 1:
        from .learn.distributed import torchrun_command

        if batch_size % nproc:
            raise FarsightError(f"--batch-size {batch_size} does not split evenly over --nproc {nproc}")
        args = _without_option(sys.argv[1:], "--nproc")
        if "train" not in args:  # called from Python (click's test runner), not from a command line
            raise FarsightError("--nproc re-runs the farsight command line; call torchrun yourself here")
        sys.exit(subprocess.call(torchrun_command(nproc, args)))
    from .learn.train import TrainConfig, train

    config = TrainConfig(
        model=model_name,
        model_config=model_config,
        split=split,
        width=width,
        height=height,
        batch_size=batch_size,
        max_steps=max_steps,
        epochs=epochs,
        lr=lr,
        seed=seed,
        device=device,
        checkpoint_every=checkpoint_every,
        augment=not no_augment,
        stages=tuple(s for s in stages.split(",") if s),
    )
    summary = train(list(data_dirs), out_dir, config, resume=resume)
    if summary.rank == 0:  # one line from a data-parallel run, not one per process
        _echo(summary)


@main.command("eval")
@click.option("--run", "run_dir", type=click.Path(path_type=Path), help="A training run to score.")
@click.option(
    "--predictions",
    type=click.Path(path_type=Path),
    help="A folder of <key>.depth.exr predictions (one float channel, Y or Z, metres) to score.",
)
@click.option(
    "--data", "data_dirs", multiple=True, type=click.Path(path_type=Path), help="Dataset directory (repeat)."
)
@click.option("--split", help="Test split (default: the run's own; random:0.6 for --predictions).")
@click.option(
    "--baselines",
    help="Comma-separated baselines to score alongside ('' for none) [default: median, pixel-median, "
    "ground-plane: EvalConfig's].",
)
@click.option(
    "--compare",
    "compare_reports",
    multiple=True,
    type=click.Path(path_type=Path),
    help="Reports to put on one figure and table (repeat), instead of scoring.",
)
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path), help="Report directory.")
@click.option("--seed", type=int, help="Seed of a random split.", **_default("EvalConfig.seed"))
@click.option(
    "--inputs",
    help="mae-* runs: inputs given at test time: rgb, rgb,sem, rgb,sparse-depth, rgb,sem,sparse-depth, "
    "rgb,partial-sem (ground and object masks) or rgb,noisy-sparse-depth (5% noise); sparse depth is the "
    "ground truth at Shi-Tomasi corners.",
)
@_user_errors
def eval_cmd(
    run_dir, predictions, data_dirs, split, baselines, compare_reports, out_dir, seed, inputs
) -> None:
    """Score depth against the ground truth out to 1000 m; write metrics.json, plots and report.md."""
    from .learn.evaluate import EvalConfig, compare, evaluate

    if compare_reports:
        compare(list(compare_reports), out_dir)
        click.echo(f"comparison of {len(compare_reports)} reports -> {out_dir / 'report.md'}")
        return
    if not data_dirs:
        raise FarsightError("give --data")
    names = {} if baselines is None else {"baselines": tuple(b for b in baselines.split(",") if b)}
    config = EvalConfig(run_dir, predictions, split, seed=seed, inputs=inputs, **names)
    _echo(evaluate(list(data_dirs), out_dir, config))


@main.command("run")
@click.argument("recipe", type=click.Path(path_type=Path))
@click.option("--dry-run", is_flag=True, help="Print the plan (run / skip per task) and do nothing.")
@click.option(
    "--workdir",
    type=click.Path(path_type=Path, file_okay=False),
    help="Where the run's cities, datasets, runs and reports go (default: the recipe's workdir, "
    "a relative path under this folder, else out/NAME).",
)
@_user_errors
def run_cmd(recipe: Path, dry_run: bool, workdir: Path | None) -> None:
    """Run a pipeline recipe (pipelines/NAME.toml): cities, renders, training, evaluation; resumes."""
    from .pipeline import run_recipe

    run_recipe(recipe, dry_run=dry_run, echo=click.echo, workdir=workdir)


@main.command("check-seeds")
@click.argument("seeds_file", type=click.Path(path_type=Path))
@_user_errors
def check_seeds(seeds_file: Path) -> None:
    """Validate a city_seeds/<city>.toml file and print its seeds in the local ENU frame."""
    import numpy as np

    from .geo.geodesy import GeoPoint, geodesic_distance_m
    from .geo.seeds import load_seeds

    seeds = load_seeds(seeds_file)
    o = seeds.origin
    click.echo(
        f"city {seeds.city}: {len(seeds.seeds)} seeds, {len(seeds.trajectories)} trajectories"
        + (f", ENU origin lat {o.lat:.7f} lon {o.lon:.7f} alt {o.alt:g} m" if o else "")
    )
    for name, s in seeds.seeds.items():
        e, n, u = seeds.world(name)
        where = s.location or "GPS only"
        height = "" if seeds.has_height(name) else " (on the ground)"
        click.echo(f"  {name:20s} E {e:10.2f}  N {n:10.2f}  U {u:8.2f} m{height}  located by {where}")
    for t in seeds.trajectories:
        a, b = seeds.seeds[t.start], seeds.seeds[t.end]
        if a.lat is not None and b.lat is not None:
            d = f"{geodesic_distance_m(GeoPoint(a.lat, a.lon), GeoPoint(b.lat, b.lon)):.1f} m geodesic"
        else:
            d = f"{float(np.linalg.norm(seeds.world(t.end) - seeds.world(t.start))):.1f} m"
        click.echo(f"  trajectory {t.name}: {t.frames} frames at {t.height_m:g} m, {d}")


@main.command("verify-depth")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option(
    "--city", "city_dir", required=True, type=click.Path(path_type=Path), help="The dataset's city."
)
@click.option("--frames", type=int, help="Random frames to check.", **_default(_VERIFY + "frames"))
@click.option("--seed", type=int, help="Seed of the frame choice.", **_default(_VERIFY + "seed"))
@click.option(
    "--rel-tol",
    type=FINITE,
    help="Largest relative error on interior pixels.",
    **_default(_VERIFY + "rel_tol"),
)
@_user_errors
def verify_depth(dataset: Path, city_dir: Path, frames: int, seed: int, rel_tol: float) -> None:
    """Re-compute depth of random frames by ray casting and compare; exit 1 if a frame disagrees."""
    from .render.verify_depth import VerifyDepthConfig
    from .render.verify_depth import verify_depth as run

    summary = run(dataset, city_dir, VerifyDepthConfig(frames=frames, seed=seed, rel_tol=rel_tol))
    *table, verdict = summary.lines()
    click.echo("\n".join(table))
    if summary.disagreeing:
        click.echo(f"error: {verdict}", err=True)
        sys.exit(1)
    click.echo(verdict)


if __name__ == "__main__":
    main()
