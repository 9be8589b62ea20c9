"""`make bench`: speed and memory of the pipeline as ratios against a bare reference in the same run.

Each case runs in a fresh subprocess (so peak RSS is its own) and prints one JSON line; the parent
collects them into bench.json and docs/benchmarks.md. These machines are shared and noisy: the
ratio between the pipeline and the bare pyrender loop over the same scene and poses, measured back
to back, is the figure that counts, not the absolute frames/s.

The package is a registry and its cases: common.py holds the registry (`case` registers a case,
`group` a group's rows) and the runner; render.py, other.py, dense.py, sfm.py, tiles.py and
demo.py the cases of their groups. `python -m farsight_data.bench [--only GROUP]`.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
from pathlib import Path

from .common import CASE_FUNCTIONS, GROUP_ROWS, machine

GROUPS = (
    "render",
    "tiling",
    "other",
    "dense",
    "dense-earth-studio",
    "sfm",
    "sfm-matching",
    "tiles",
    "variety",
    "demo",
)


def load_cases() -> None:
    """Import every group module (a fixed list: nothing is discovered), so CASE_FUNCTIONS and
    GROUP_ROWS are complete."""
    from . import demo, dense, other, render, sfm, tiles  # noqa: F401  (they register themselves)

    if set(GROUP_ROWS) != set(GROUPS):
        raise RuntimeError(f"benchmark groups registered {sorted(GROUP_ROWS)} != {sorted(GROUPS)}")


def run_all(work: Path, only: str | None = None) -> list[dict]:
    """Every benchmark group in GROUPS order (or one of them), each row stamped with its group,
    machine and date."""
    load_cases()
    rows = []
    for name in GROUPS:
        if only in (None, name):
            rows += [{**r, "group": name} for r in GROUP_ROWS[name](work)]
    stamp = {"machine": machine(), "date": dt.date.today().isoformat()}
    return [{**r, **stamp} for r in rows]


def merge_rows(new: list[dict], out_json: Path) -> list[dict]:
    """The new rows, with the rows of other groups kept from an earlier bench.json (--only)."""
    groups = {r["group"] for r in new}
    old = json.loads(out_json.read_text())["results"] if out_json.exists() else []
    kept = [r for r in old if r.get("group") not in groups and "machine" in r]
    merged = kept + new
    return sorted(merged, key=lambda r: GROUPS.index(r["group"]) if r.get("group") in GROUPS else 99)


def write_reports(rows: list[dict], out_md: Path, out_json: Path) -> None:
    date = dt.date.today().isoformat()
    who = machine()
    gl = next((r["bare"]["opengl"] for r in rows if "opengl" in r.get("bare", {})), {})
    data = {"date": date, "machine": who, "opengl": gl, "results": rows}
    out_json.write_text(json.dumps(data, indent=2) + "\n")
    lines = [
        "# Benchmarks",
        "",
        "Written by `make bench` (farsight_data/bench/); rerun it to refresh. Ratios compare the pipeline",
        "with a bare reference measured in the same run, on the same machine: these machines are shared",
        "and noisy, so the ratio is the figure, not the absolute rate.",
        "",
        f"Machine: {who}; OpenGL: {gl.get('renderer', '?')} via {gl.get('platform', '?')}; date {date}.",
        "",
        "| what | machine | date | figure | reference | ratio |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        ratio = f"{r['ratio']:.3g}"
        if "target" in r:
            ratio += f" (target {r['target']})"
        elif "ratio_with_setup" in r:
            ratio += f" ({r['ratio_with_setup']:.2f} vs. loop + setup)"
        lines.append(
            f"| {r['what']} | {r['machine']} | {r['date']} | {r['figure']} | {r['reference']} | {ratio} |"
        )
    lines += [
        "",
        "- *render-trajectory on one core*: the process pinned to one core (sched_setaffinity) and",
        "  llvmpipe to one raster thread (LP_NUM_THREADS=1). Figure: `render_trajectories` end to end",
        "  (city load, scene upload, ground ray casts, the render pass, PNG/EXR encoding on a worker",
        "  thread, tar writing, sha256, progress records). Reference: the bare render loop, our",
        "  renderer's passes (on EGL one pass: RGB with its depth pre-pass, precise depth and labels in",
        "  a second render target; on OSMesa RGB, precise depth and labels apart) over the same poses;",
        "  ratio = pipeline frames/s / loop frames/s (1.0 = no overhead), each the median of 3 rounds",
        "  of the four run in turn. pyrender's two plain passes (RGB+24-bit depth, labels) and its",
        "  RGB+depth pass alone (what a user scripting pyrender for RGB-D runs) are shown too.",
        "  The pipeline's frames' part (RenderSummary.frames_seconds: renderer start and scene upload,",
        "  frames, encoding, shards written; the set-up before it, mostly importing trimesh and",
        "  loading the mesh, apart) is its per-frame rate, the figure a long run tends to.",
        "- *scaling curve*: `--workers N` processes, unpinned, on the full city; ratio = speed-up at the",
        "  machine's core count.",
        "- *a frame of render-trajectory*: a shard renderer's work per frame (RGB with the depth",
        "  pre-pass, precise depth + labels, encoding, tar entry, sha256) against pyrender's two plain",
        "  passes, interleaved frame by frame in one pinned process: the per-core rate at steady",
        "  state, which this machine's load cannot tilt; ratio = pyrender's ms / ours.",
        "- *a frame with a look*: render, look and encoding against render and encoding at the same",
        "  pose (each with its own sun), interleaved frame by frame; ratio = without / with.",
        "- *precise depth*: (RGB pass + precise depth pass) time / plain RGB+depth pass time, interleaved",
        "  per frame.",
        "- *huge mesh*: the full city with every triangle subdivided (textures kept), rendered from",
        "  street-level poses; ratio = untiled ms/frame / tiled ms/frame. Peak RSS includes the",
        "  subdivision itself.",
        "- *build-city dense*: the filmed aerial orbit of tests/test_dense.py with 60 frames over 150",
        "  degrees (garden city, 800 m, 220 m out, 130 m up, H.264), `--workers 1` so the per-view",
        "  figure is one core's; depth against the true city at the true cameras (every 3rd), colour",
        "  against the frames at the cameras as registered. Reference for the per-view cost: OpenCV",
        "  SGBM alone on two padded 640x480 pairs (the floor: no warps, no I/O, no normals). The",
        "  forward flight and the street drive (highrise city, 800 m; its first trajectory at 2 m, a",
        "  frame every 2 m, looking ahead) are filmed the same way (`bench._dense_poses`).",
        "- *make demo from nothing*: `farsight run pipelines/demo.toml` with its workdir under `.bench`,",
        "  removed first; ratio = wall time / the 15-minute budget. Peak RSS: the largest of the run's",
        "  process and its render workers.",
        "- *SfM mapping* (group sfm, farsight_data/bench/sfm.py): a flight along a circle of 800 m",
        "  radius over the garden city (2.4 km), 120 m up, pitched 40 degrees down, a frame every 5 m",
        "  (100 frames an eighth of the circle, 1000 nearly all), 320x240; the database (features and",
        "  sequential matches) built once per length, each route mapping from a copy of it in its own",
        "  process: one global mapper, one incremental mapper (up to 300 frames), and build-city's",
        "  chunked route (50 frames a chunk, overlap 10; merge and global bundle adjustment included) at",
        "  1 worker pinned to 1 core and 2 workers pinned to 2 (each chunk's mapper on one thread), so 2",
        "  against 1 is its scaling; one mapper has every core. Centres: median distance to the true",
        "  cameras after the best similarity, as a share of the circuit's extent. Peak RSS: the largest",
        "  of the process and its workers.",
        "- *SfM matching* (group sfm-matching, farsight_data/bench/sfm.py): the same circuits' frames",
        "  copied under names from a hash (an unordered set), matched by retrieval (a vocabulary tree",
        "  trained on the set's own features; 20 retrieved images a query) and mapped by one global",
        "  mapper; reference: exhaustive matching of the set (up to 100 frames), else the sequence's own",
        "  sequential matching. Ratio = (vocabulary + matching) / the reference's matching. Then the",
        "  300-frame circuit's database built with its sequential matching in batches",
        "  (reconstruct/sfm_matching.py) on 2 worker processes pinned to 2 cores against 1 pinned to 1",
        "  (ratio: the speed-up), and one process with both cores (what runs without batches); the rows",
        "  of every pair's matches and geometry compared by digest.",
        "- `python -m farsight_data.bench --only GROUP` (render, tiling, other, dense, sfm,",
        "  sfm-matching, tiles, variety, demo) reruns one group and keeps the",
        "  other rows (with their own machine and date).",
        "",
    ]
    out_md.parent.mkdir(parents=True, exist_ok=True)
    out_md.write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--one", nargs=2, metavar=("KIND", "CASE"), help=argparse.SUPPRESS)
    parser.add_argument("--work", type=Path, default=Path(".bench"))
    parser.add_argument("--out-md", type=Path, default=Path("docs/benchmarks.md"))
    parser.add_argument("--out-json", type=Path, default=Path("bench.json"))
    parser.add_argument("--only", choices=GROUPS, help="Run one group; keep the other rows of bench.json.")
    parser.add_argument("--cores", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    if args.cores:
        # before OpenGL is loaded: llvmpipe sizes its thread pool when it starts
        os.sched_setaffinity(0, set(sorted(os.sched_getaffinity(0))[: args.cores]))
        os.environ["LP_NUM_THREADS"] = str(args.cores)
    if args.one:
        kind, name = args.one
        load_cases()
        if kind not in CASE_FUNCTIONS:
            parser.error(f"unknown benchmark case {kind!r}; known: {', '.join(sorted(CASE_FUNCTIONS))}")
        result = CASE_FUNCTIONS[kind](name, args.work)
        print(json.dumps(result))
        return
    args.work.mkdir(parents=True, exist_ok=True)
    rows = merge_rows(run_all(args.work, args.only), args.out_json)
    write_reports(rows, args.out_md, args.out_json)
    for r in rows:
        print(f"{r['what']}: {r['figure']}; {r['reference']}; ratio {r['ratio']:.2f}")
    print(f"wrote {args.out_md} and {args.out_json}")
