"""`farsight eval`: score a trained run, or any model's predictions, against a dataset, next to
baselines that need no training; metrics.json, plots and report.md.

Resolution: a run is scored at the resolution it was trained at (ground truth resized with
nearest-neighbour sampling); predictions given as files are scored at the dataset's resolution.
Baselines are scored at the same resolution as the method next to them.
"""

from __future__ import annotations

import json
import shlex
import sys
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FarsightError
from ..fileio import atomic_path, machine_info, nan_to_null, package_versions, read_json, write_json_atomic
from .metrics import FAR_BANDS, NAMES, RANGE_CAPS_M, RANGES_M, DepthAccumulator, semantic_metrics

BASELINES = ("median", "pixel-median", "ground-plane")
DEPTH_BIN_EDGES_M = np.geomspace(1.0, 1000.0, 16)


def _run_predictor(run_dir: Path, inputs: str | None = None):
    import torch

    from ..models import load_run_model, read_run_info
    from ..render.camera import camera_channels

    info = read_run_info(run_dir)
    model = load_run_model(run_dir, info)
    size = info.size
    if inputs is not None:
        from ..models.mae import INPUT_SETS

        if inputs not in INPUT_SETS:
            raise FarsightError.about("inputs", f"inputs {inputs!r}: choose one of {', '.join(INPUT_SETS)}")
        if not model.takes_partial_inputs:
            raise FarsightError.about(
                "inputs", f"inputs: model {info.model} takes RGB only (use an mae-* run)"
            )

    def predict(item) -> dict[str, np.ndarray]:
        out = {}
        camera = None
        if model.needs_camera:  # the pose's view of the ground, at the scored resolution
            w, h = item["rgb"].shape[-1], item["rgb"].shape[-2]
            K, pose = item["K"].numpy(), item["cam_to_world"].numpy()
            camera = torch.from_numpy(camera_channels(K, pose, w, h))[None]
        with torch.no_grad():
            if inputs is not None:
                from ..models.mae import evaluation_batch

                batch, given = evaluation_batch(item, inputs)
                res = model.predict({**batch, "camera": camera}, given)
                return {
                    "depth": res["depth"][0, 0].numpy(),
                    **({"semantics": res["semantics"][0].numpy()} if "semantics" in res else {}),
                }
            if "depth" in model.predicts:
                out["depth"] = model.predict_depth(item["rgb"][None], camera)[0, 0].numpy()
            if "semantics" in model.predicts:
                out["semantics"] = model.predict_semantics(item["rgb"][None], camera)[0].numpy()
        return out

    return info.model, predict, size, info


def _file_predictor(pred_dir: Path, keys: list[str]):
    from ..dataset.exr import read_depth_exr

    missing = [k for k in keys if not (pred_dir / f"{k}.depth.exr").exists()]
    if missing:
        shown = ", ".join(missing[:10]) + (f" ... ({len(missing)} in all)" if len(missing) > 10 else "")
        raise FarsightError(
            f"{pred_dir}: no prediction for {len(missing)} of {len(keys)} test frames "
            f"(expected <key>.depth.exr, one float channel, Y or Z, in metres): {shown}"
        )

    def predict(item) -> dict[str, np.ndarray]:
        return {"depth": read_depth_exr(pred_dir / f"{item['key']}.depth.exr")}

    return predict


def _baselines(train_frames, names) -> dict[str, Callable]:
    depths = np.stack([it["depth"][0].numpy() for it in train_frames.items])
    valid = depths > 0
    if not valid.any():
        raise FarsightError("the training frames have no valid depth for the baselines")
    median = float(np.median(depths[valid]))
    stack = np.where(valid, depths, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # pixels that are sky in every frame: all NaN
        per_pixel = np.nanmedian(stack, axis=0)
    per_pixel = np.where(np.isfinite(per_pixel), per_pixel, median)
    out = {}
    if "median" in names:
        out["median"] = lambda item: {"depth": np.full(item["depth"].shape[1:], median, np.float32)}
    if "pixel-median" in names:
        out["pixel-median"] = lambda item: {"depth": per_pixel.astype(np.float32)}
    if "ground-plane" in names:
        from ..render.camera import ground_plane_depth

        def ground(item) -> np.ndarray:
            # the ground z = 0 world plane seen from the camera's pose; the median above the horizon
            h, w = item["depth"].shape[1:]
            depth = ground_plane_depth(item["K"].numpy(), item["cam_to_world"].numpy(), w, h)
            depth = np.where(np.isfinite(depth), depth, median)
            return {"depth": np.clip(depth, 0.1, 1000.0).astype(np.float32)}

        out["ground-plane"] = ground
    return out


@dataclass(frozen=True)
class EvalConfig:
    """What an evaluation scores and against what; an invalid one cannot be made."""

    run: Path | None = None
    """a training run directory (give this or `predictions`)"""
    predictions: Path | None = None
    """a directory of <key>.npy depth predictions (give this or `run`)"""
    split: str | None = None
    """test split (default: the run's own; random:0.6 for predictions)"""
    baselines: tuple[str, ...] = BASELINES
    n_examples: int = 4
    """test frames drawn in examples.png"""
    seed: int = 0
    """seed of a random split"""
    inputs: str | None = None
    """mae-* runs: the inputs given at test time (default: the run's own)"""

    def __post_init__(self) -> None:
        if (self.run is None) == (self.predictions is None):
            raise FarsightError("give one of --run and --predictions")
        unknown = [b for b in self.baselines if b not in BASELINES]
        if unknown:
            raise FarsightError(
                f"unknown baseline(s) {', '.join(unknown)}; choose from {', '.join(BASELINES)}"
            )
        if self.n_examples < 0:
            raise FarsightError(f"n_examples must be >= 0, got {self.n_examples}")


@dataclass
class EvalSummary:
    out_dir: Path
    metrics: dict
    """what metrics.json holds"""

    def lines(self) -> list[str]:
        """One line per method (and its semantic scores), then where the report is."""
        out = []
        for name, r in self.metrics["methods"].items():
            if "semantics" in r:
                sem = r["semantics"]
                out.append(f"{name:32s} pixel accuracy {sem['pixel_accuracy']:.3f}  mIoU {sem['miou']:.3f}")
            m = r.get("images", {})
            if m:
                far = r.get("ranges", {}).get(FAR_BANDS[-1], {})
                out.append(
                    f"{name:32s} abs_rel {m['abs_rel']:.4f}  rmse {m['rmse']:8.2f} m  "
                    f"si_log_rmse {m['si_log_rmse']:.4f}  delta1 {m['delta1']:.3f}"
                    + (
                        f"  {FAR_BANDS[-1]} m within 10% {far['within10']:.3f} / 25% {far['within25']:.3f}"
                        if "within10" in far
                        else ""
                    )
                )
        return [*out, f"report: {self.out_dir / 'report.md'}"]


def evaluate(data_dirs: list[Path], out_dir: Path, config: EvalConfig) -> EvalSummary:
    """Score a run or prediction files on `data_dirs` into `out_dir`; see the module doc."""
    import torch

    from .data import DepthFrames, keys_by_city, parse_split

    run, predictions, split, seed, inputs = (
        config.run,
        config.predictions,
        config.split,
        config.seed,
        config.inputs,
    )
    baselines, n_examples = config.baselines, config.n_examples
    out_dir = Path(out_dir)
    methods: dict[str, Callable] = {}
    described = {}
    if run is not None:
        from ..models import read_run_split

        name, predict, size, info = _run_predictor(Path(run), inputs)
        if split is None:
            train_keys, test_keys = read_run_split(Path(run))
            described = {"split": str(info.train.get("split")), "from": "the run's split.json"}
        else:
            sp = parse_split(split, keys_by_city(data_dirs), seed)
            train_keys, test_keys = sp.train, sp.test
            described = {"split": split}
        methods[f"{name} ({Path(run).name})" + (f" inputs {inputs}" if inputs else "")] = predict
    else:
        sp = parse_split(split or "random:0.6", keys_by_city(data_dirs), seed)
        train_keys, test_keys = sp.train, sp.test
        described = {"split": split or "random:0.6"}
        if split == "all":  # score every frame; baselines then see the same frames they are scored on
            test_keys = train_keys
            described["note"] = "all frames scored; baselines fitted on the same frames"
        size = None
    if not test_keys:
        raise FarsightError.about("split", "no test frames: the run was trained with split 'all'; give split")
    if size is None:
        from ..dataset.shards import DatasetReader

        first = next(iter(DatasetReader(data_dirs[0])))
        size = (first.rgb.shape[1], first.rgb.shape[0])
    test = DepthFrames(data_dirs, test_keys, size)
    if predictions is not None:
        methods[f"predictions ({Path(predictions).name})"] = _file_predictor(
            Path(predictions), [it["key"] for it in test.items]
        )
    if baselines and train_keys:
        methods.update(_baselines(DepthFrames(data_dirs, train_keys, size), baselines))
    results, binned, examples = {}, {}, {}
    for name, predict in methods.items():
        acc = DepthAccumulator()
        sem_pred, sem_true = [], []
        for i, item in enumerate(test.items):
            out = predict(item)
            if "semantics" in out:
                sem_pred.append(out["semantics"].ravel())
                sem_true.append(item["semantics"].numpy().ravel())
            if "depth" not in out:
                continue
            pred = out["depth"]
            if pred.shape != tuple(item["depth"].shape[1:]):
                raise FarsightError(
                    f"{name}: prediction for {item['key']} is {pred.shape[1]}x{pred.shape[0]}, "
                    f"the truth {size[0]}x{size[1]}"
                )
            if not np.isfinite(pred).all():
                bad = int((~np.isfinite(pred)).sum())
                raise FarsightError(
                    f"{name}: prediction for {item['key']} has {bad} values that are not finite "
                    "(NaN or infinity): not scored"
                )
            acc.add(pred, item["depth"][0].numpy())
            if i < n_examples:
                examples.setdefault(name, []).append(pred)
        results[name] = acc.result()
        if sem_pred:
            results[name]["semantics"] = semantic_metrics(np.concatenate(sem_pred), np.concatenate(sem_true))
        binned[name] = acc.binned(DEPTH_BIN_EDGES_M) if acc.pred else None
    out_dir.mkdir(parents=True, exist_ok=True)
    command = " ".join(shlex.quote(a) for a in sys.argv) if sys.argv else ""
    metrics = {
        "methods": results,
        "by_depth": binned,
        "data": [str(Path(d).resolve()) for d in data_dirs],
        "split": {**described, "train": len(train_keys), "test": len(test_keys)},
        "resolution": list(size),
        "command": command,
        "versions": package_versions(),
        "machine": {**machine_info(), "torch_cpu_capability": torch.backends.cpu.get_cpu_capability()},
    }
    write_json_atomic(out_dir / "metrics.json", nan_to_null(metrics))
    curves = {n: b for n, b in binned.items() if b}
    if curves:
        plot_rmse_vs_depth(curves, out_dir / "rmse_vs_depth.png")
    first = next((n for n in methods if n in examples), None)
    if first is not None:
        plot_examples(test.items[:n_examples], examples[first], first, out_dir / "examples.png")
    write_report(metrics, out_dir / "report.md")
    return EvalSummary(out_dir, metrics)


CURVES = ("rmse", "abs_rel", "delta1", "within10", "within25")
"""the per-bin curves of by_depth (rmse and abs_rel always; the rest in reports since they were
binned)"""


def plot_rmse_vs_depth(curves: dict[str, dict], out_png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = (len(curves) + 1) // 2  # legend rows below the plots, two columns
    fig, axes = plt.subplots(1, 5, figsize=(23, 4.2 + 0.2 * rows), layout="constrained")
    # more curves than the default cycle's 10 colours: 20 distinct ones
    colours = plt.cm.tab20(np.arange(len(curves)) % 20) if len(curves) > 10 else [None] * len(curves)
    for (name, b), colour in zip(curves.items(), colours, strict=True):
        e = np.asarray(b["edges_m"])
        centres = np.sqrt(e[:-1] * e[1:])
        # an empty bin is null in metrics.json: a gap in the curve
        curve = {k: np.array(b[k], dtype=float) for k in CURVES if k in b}
        axes[0].plot(centres, curve["rmse"], marker="o", label=name, color=colour)
        axes[1].plot(centres, curve["abs_rel"], marker="o", label=name, color=colour)
        if "delta1" in curve:  # reports from before it was binned have none
            axes[2].plot(centres, curve["delta1"], marker="o", label=name, color=colour)
        if "within10" in curve:  # nor these, before the far field had its own figure
            (line,) = axes[3].plot(centres, curve["within10"], marker="o", color=colour)
            axes[3].plot(centres, curve["within25"], marker="x", ls="--", color=line.get_color())
        axes[4].bar(centres, b["n_pixels"], width=np.diff(e) * 0.8, alpha=0.4, label=name)
    titles = (
        "RMSE (m)",
        "absolute relative error",
        "delta1 (max(p/g, g/p) < 1.25)",
        "share within 10% (o) and 25% (x, dashed)",
        "pixels per bin",
    )
    for ax, title in zip(axes, titles, strict=True):
        ax.set_xscale("log")
        ax.set_xlabel("true depth (m)")
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_yscale("log")
    axes[2].set_ylim(0, 1)
    axes[3].set_ylim(0, 1)
    for ax in axes[:4]:  # the bands a depth sensor does not reach
        ax.axvspan(float(FAR_BANDS[0].split("-")[0]), 1000.0, color="0.9", zorder=0)
    axes[4].set_yscale("log")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=2, fontsize=8)
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, format="png", dpi=80)
    plt.close(fig)


def plot_examples(items, preds, name: str, out_png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    n = len(items)
    fig, axes = plt.subplots(n, 4, figsize=(14, 2.8 * n + 0.5), squeeze=False, layout="constrained")
    cmap = matplotlib.colormaps["turbo"].with_extremes(bad="black")
    for row, item, pred in zip(axes, items, preds, strict=True):
        truth = item["depth"][0].numpy()
        row[0].imshow(item["rgb"].permute(1, 2, 0).numpy())
        row[0].set_title(item["key"], fontsize=8)
        row[1].imshow(np.ma.masked_equal(truth, 0), cmap=cmap, norm=LogNorm(1, 1000))
        row[1].set_title("truth (m, log)", fontsize=8)
        row[2].imshow(np.ma.masked_less_equal(pred, 0), cmap=cmap, norm=LogNorm(1, 1000))
        row[2].set_title(f"{name}", fontsize=8)
        err = np.where(truth > 0, np.abs(pred - truth) / np.maximum(truth, 1e-6), np.nan)
        im = row[3].imshow(np.ma.masked_invalid(err), cmap="magma", vmin=0, vmax=1)
        row[3].set_title("abs rel error (black: no truth)", fontsize=8)
        for ax in row:
            ax.set_axis_off()
    fig.colorbar(im, ax=axes[:, 3].tolist(), fraction=0.05)
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, format="png", dpi=70)
    plt.close(fig)


def _num(value, spec: str = ".3f") -> str:
    """A metric for the report: 3 decimals, or - where it is undefined (null, NaN)."""
    return "-" if value is None or value != value else format(value, spec)


def _table(results: dict[str, dict], key: str) -> list[str]:
    lines = ["| method | " + " | ".join(NAMES) + " | pixels |", "|---" * (len(NAMES) + 2) + "|"]
    for name, r in results.items():
        m = r.get(key, {})
        lines.append(
            f"| {name} | "
            + " | ".join(_num(m[k], ".4g") if k in m else "-" for k in NAMES)
            + f" | {r.get('n_pixels', 0)} |"
        )
    return lines


def _resolution(metrics: dict) -> str:
    w, h = metrics["resolution"]
    return f"resolution {w}x{h}" if w != "-" else "resolution: each method at its own (see its report)"


def _far_field(results: dict[str, dict]) -> list[str]:
    """The report's first table: beyond a depth sensor's reach, the share of pixels whose depth is
    right to within 10% and 25%, per band (pooled over the band's pixels)."""
    header = " | ".join(f"{band} m within 10% | within 25%" for band in FAR_BANDS)
    lines = [
        "## The far field",
        "",
        "Share of pixels whose predicted depth is within 10% (and 25%) of the truth, per band of",
        "true depth, pooled over the band's pixels.",
        "",
        f"| method | {header} | pixels |",
        "|---" * (2 * len(FAR_BANDS) + 2) + "|",
    ]
    for name, r in results.items():
        bands = [r.get("ranges", {}).get(band, {}) for band in FAR_BANDS]
        cells = [_num(b.get(k)) if k in b else "-" for b in bands for k in ("within10", "within25")]
        counts = " / ".join(str(b.get("n_pixels", 0)) for b in bands)
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {counts} |")
    return [*lines, ""]


def write_report(metrics: dict, out_md: Path | None) -> str:
    """report.md of `metrics` (its figures linked where they exist beside it); written to `out_md`
    unless that is None. Returns the text."""
    res = metrics["methods"]
    lines = [
        "# Depth evaluation",
        "",
        f"Data: {', '.join(metrics['data'])}; split {metrics['split']}; " + _resolution(metrics) + ".",
        "",
        *_far_field(res),
        "## Averaged over images (as in the papers)",
        "",
        *_table(res, "images"),
        "",
        "## Pooled over pixels",
        "",
        *_table(res, "pixels"),
        "",
        "## RMSE (m) by true depth",
        "",
        "Bands hold each true depth once; the caps 0-80 m (KITTI's) and 0-250 m (DDAD's) are cumulative:",
        "every pixel nearer than the cap, for comparison with published results (their abs_rel and",
        "SILog are in metrics.json under `ranges`).",
        "",
        "| method | "
        + " | ".join([f"{lo:g}-{hi:g} m" for lo, hi in RANGES_M] + [f"0-{c:g} m (cap)" for c in RANGE_CAPS_M])
        + " |",
        "|---" * (len(RANGES_M) + len(RANGE_CAPS_M) + 1) + "|",
    ]
    keys = [f"{lo:g}-{hi:g}" for lo, hi in RANGES_M] + [f"0-{c:g}" for c in RANGE_CAPS_M]
    for name, r in res.items():
        cells = []
        for key in keys:
            b = r.get("ranges", {}).get(key, {})
            cells.append(f"{_num(b['rmse'], '.3g')} ({b['n_pixels']} px)" if "rmse" in b else "-")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    sem = {n: r["semantics"] for n, r in res.items() if "semantics" in r}
    if sem:
        names = ["sky", "ground", "building", "vegetation", "object"]
        lines += [
            "",
            "## Semantics",
            "",
            "| method | pixel acc | mIoU | " + " | ".join(f"IoU {c}" for c in names) + " |",
            "|---" * (len(names) + 3) + "|",
        ]
        for n, m in sem.items():
            ious = [_num(m["classes"][str(c)]["iou"]) if str(c) in m["classes"] else "-" for c in range(5)]
            lines.append(
                f"| {n} | {_num(m['pixel_accuracy'])} | {_num(m['miou'])} | " + " | ".join(ious) + " |"
            )
    shares = [r["masked_share"] for r in res.values() if isinstance(r.get("masked_share"), int | float)]
    masked = f" ({100 * shares[0]:.1f}% of the test pixels here, `masked_share`)" if shares else ""
    lines += [
        "",
        f"Pixels without ground truth (depth 0: sky, and in source frames where the city has no surface "
        f"or the photo disagrees with it) never enter a metric{masked}; predictions <= 0 are excluded and "
        "counted (`n_excluded_pred_le_0` in metrics.json).",
        "",
    ]
    if out_md is not None and (out_md.parent / "rmse_vs_depth.png").exists():
        lines += ["![RMSE and relative error against true depth](rmse_vs_depth.png)", ""]
    if out_md is not None and (out_md.parent / "examples.png").exists():
        lines += ["![examples](examples.png)", ""]
    lines += ["Command:", "", "```", metrics.get("command", ""), "```", ""]
    text = "\n".join(lines)
    if out_md is not None:
        out_md.write_text(text)
    return text


def _read_report(path: Path) -> tuple[dict, dict]:
    """(methods, curves by depth) of an eval report's metrics.json, checked by type before any of it
    is drawn or tabled: a report handed over from elsewhere is a file from elsewhere."""
    from ..untrusted import array, integer, number, table

    m = table(read_json(path, "report"), f"{path}: the document")
    methods = table(m.get("methods"), f"{path}: field 'methods'")
    curves = table(m.get("by_depth", {}), f"{path}: field 'by_depth'")

    def numbers(values, where, n):
        values = array(values, where, 1000)
        if n is not None and len(values) != n:
            raise FarsightError(f"{where} must hold {n} values, got {len(values)}")
        return [None if v is None else number(v, where, -1e300, 1e300) for v in values]

    for name, r in methods.items():
        where = f"{path}: method {name!r:.80}"
        table(r, where)
        try:  # a result is what write_report can show: render its rows once
            write_report({"methods": {name: r}, "data": [], "split": "", "resolution": ["-", "-"]}, None)
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
            why = f"{type(exc).__name__}: {exc!s:.100}"
            raise FarsightError(f"{where} is not an eval result ({why})") from None
    for name, b in curves.items():
        where = f"{path}: field 'by_depth' {name!r:.80}"
        if name not in methods:
            raise FarsightError(f"{where} names no method of the report")
        if not b:
            continue
        table(b, where)
        edges = numbers(b.get("edges_m"), f"{where} 'edges_m'", None)
        if len(edges) < 2 or None in edges or min(edges) <= 0:
            raise FarsightError(f"{where} 'edges_m' must be at least 2 positive numbers")
        for key in CURVES:
            if key in b or key in ("rmse", "abs_rel"):
                numbers(b.get(key), f"{where} {key!r}", len(edges) - 1)
        counts = array(b.get("n_pixels"), f"{where} 'n_pixels'", 1000)
        if len(counts) != len(edges) - 1:
            raise FarsightError(f"{where} 'n_pixels' must hold {len(edges) - 1} counts")
        for c in counts:
            integer(c, f"{where} 'n_pixels'", 0, 2**62)
    return methods, curves


def compare(reports: list[Path], out_dir: Path) -> dict:
    """Several reports on one figure and one table."""
    curves, results, seen = {}, {}, {}
    for rep in reports:
        methods, by_depth = _read_report(Path(rep) / "metrics.json")
        for name, result in methods.items():
            b = by_depth.get(name)
            # a baseline scored on the same test set by several reports appears once
            fingerprint = json.dumps(result, sort_keys=True)
            if seen.get(name) == fingerprint:
                continue
            seen.setdefault(name, fingerprint)
            label = f"{Path(rep).name}: {name}"
            if b:
                curves[label] = b
            results[label] = result
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if curves:
        plot_rmse_vs_depth(curves, out_dir / "rmse_vs_depth.png")
    metrics = {
        "methods": results,
        "by_depth": curves,
        "data": [str(r) for r in reports],
        "split": "per report",
        "resolution": ["-", "-"],
        "command": " ".join(shlex.quote(a) for a in sys.argv),
    }
    write_json_atomic(out_dir / "metrics.json", nan_to_null(metrics))
    write_report(metrics, out_dir / "report.md")
    return metrics
