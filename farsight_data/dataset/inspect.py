"""`farsight inspect`: dataset statistics and a contact sheet (RGB, log-depth, semantics)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FarsightError
from ..fileio import atomic_path
from ..semantics import CLASS_COLOURS, CLASS_NAMES, SKY
from .shards import DatasetReader, Sample

HIST_EDGES_M = (0.1, 1, 10, 50, 100, 250, 500, 750, 1000)
RANGES_M = ((0, 10), (10, 100), (100, 250), (250, 500), (500, 1000))
TEMPLATE_STRIDE = 4
"""the variety figure samples every 4th pixel of every 4th row (memory: frames x W x H / 16 floats)"""


@dataclass
class DatasetStats:
    frames: int
    pixels: int
    frac_depth_over_100m: float
    frac_depth_over_500m: float
    frac_no_depth: float
    frac_sky: float
    depth_max_m: float
    histogram_edges_m: tuple[float, ...]
    histogram_fractions: tuple[float, ...]
    class_fractions: dict[str, float]
    range_fractions: dict[str, float]
    """fraction of valid pixels in each of the evaluation's depth bands"""
    template_abs_rel: float | None
    """variety: abs_rel of the per-pixel median depth of all frames against each frame (averaged
    over frames); None when the frames differ in size"""

    def text(self) -> str:
        lines = [
            f"frames: {self.frames}",
            f"pixels with depth > 100 m: {self.frac_depth_over_100m:.2%}",
            f"pixels with depth > 500 m: {self.frac_depth_over_500m:.2%}",
            f"pixels without depth (sky, beyond far): {self.frac_no_depth:.2%}",
            f"sky fraction (semantics): {self.frac_sky:.2%}",
            f"max depth: {self.depth_max_m:.1f} m",
            "depth histogram (fraction of valid pixels):",
        ]
        e = self.histogram_edges_m
        peak = max(self.histogram_fractions) or 1.0
        for i, f in enumerate(self.histogram_fractions):
            lines.append(f"  {e[i]:7.1f} - {e[i + 1]:7.1f} m  {f:6.2%}  {'#' * int(round(40 * f / peak))}")
        lines.append("classes: " + ", ".join(f"{k} {v:.1%}" for k, v in self.class_fractions.items()))
        lines.append(
            "depth bands (fraction of valid pixels): "
            + ", ".join(f"{k} m {v:.1%}" for k, v in self.range_fractions.items())
        )
        if self.template_abs_rel is not None:
            lines.append(
                f"variety: one per-pixel median depth explains the frames to abs_rel "
                f"{self.template_abs_rel:.3f} (near 0: every frame alike; the higher, the more a model "
                "must read depth from the image)"
            )
        return "\n".join(lines)


def dataset_stats(samples) -> DatasetStats:
    n = pixels = over100 = over500 = nodepth = sky = 0
    dmax = 0.0
    hist = np.zeros(len(HIST_EDGES_M) - 1)
    classes = np.zeros(256)
    small: list[np.ndarray] = []
    for s in samples:
        d = s.depth_m
        small.append(d[::TEMPLATE_STRIDE, ::TEMPLATE_STRIDE].astype(np.float32))
        n += 1
        pixels += d.size
        over100 += int((d > 100).sum())
        over500 += int((d > 500).sum())
        nodepth += int((d == 0).sum())
        sky += int((s.semantics == SKY).sum())
        dmax = max(dmax, float(d.max()))
        hist += np.histogram(d[d > 0], bins=HIST_EDGES_M)[0]
        classes += np.bincount(s.semantics.ravel(), minlength=256)
    if n == 0:
        raise FarsightError("the dataset has no samples")
    valid = max(hist.sum(), 1)
    bands = np.histogram(
        np.concatenate([x[x > 0] for x in small]) if small else [], bins=[r[0] for r in RANGES_M] + [1000.0]
    )[0]
    return DatasetStats(
        frames=n,
        pixels=pixels,
        frac_depth_over_100m=over100 / pixels,
        frac_depth_over_500m=over500 / pixels,
        frac_no_depth=nodepth / pixels,
        frac_sky=sky / pixels,
        depth_max_m=dmax,
        histogram_edges_m=HIST_EDGES_M,
        histogram_fractions=tuple(float(h / valid) for h in hist),
        class_fractions={CLASS_NAMES[c]: float(classes[c] / pixels) for c in CLASS_NAMES if classes[c] > 0},
        range_fractions={
            f"{a}-{b}": float(k / max(bands.sum(), 1)) for (a, b), k in zip(RANGES_M, bands, strict=True)
        },
        template_abs_rel=template_abs_rel(small),
    )


def template_abs_rel(depths: list[np.ndarray]) -> float | None:
    """abs_rel of the per-pixel median of `depths` (valid pixels only; 0 = no depth) against each
    of them, averaged over the frames that share a valid pixel with it: the evaluation's
    per-pixel-median baseline, fitted to the frames it is scored on."""
    if not depths or any(d.shape != depths[0].shape for d in depths):
        return None
    import warnings

    stack = np.where(np.stack(depths) > 0, np.stack(depths), np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # pixels with no depth in any frame
        template = np.nanmedian(stack, axis=0)
    scores = []
    for d in stack:
        both = np.isfinite(d) & np.isfinite(template)
        if both.any():
            scores.append(float(np.mean(np.abs(template[both] - d[both]) / d[both])))
    return float(np.mean(scores)) if scores else None


def contact_sheet(samples: list[Sample], out_png: Path, title: str = "") -> Path:
    """One row per sample: RGB, depth (log colour scale, metres) and semantics with a legend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm
    from matplotlib.patches import Patch

    if not samples:
        raise FarsightError("no samples to show")
    ids = sorted(CLASS_COLOURS)
    lut = np.zeros((256, 3), np.uint8)
    for c in ids:
        lut[c] = CLASS_COLOURS[c]
    n = len(samples)
    fig, axes = plt.subplots(n, 3, figsize=(13.5, 3.4 * n + 1.2), squeeze=False, layout="constrained")
    cmap = matplotlib.colormaps["turbo"].with_extremes(bad="black")
    norm = LogNorm(vmin=1.0, vmax=1000.0)
    im = None
    for row, s in zip(axes, samples, strict=True):
        row[0].imshow(s.rgb)
        row[0].set_title(s.key, fontsize=9)
        d = np.ma.masked_equal(s.depth_m, 0.0)
        im = row[1].imshow(d, cmap=cmap, norm=norm)
        row[1].set_title(f"depth (max {s.depth_m.max():.0f} m; black = none)", fontsize=9)
        row[2].imshow(lut[s.semantics])
        row[2].set_title("semantics", fontsize=9)
        for ax in row:
            ax.set_axis_off()
    fig.colorbar(
        im, ax=axes[:, 1].tolist(), location="bottom", fraction=0.03, pad=0.02, label="depth (m, log scale)"
    )
    handles = [Patch(color=np.array(CLASS_COLOURS[c]) / 255, label=f"{c} {CLASS_NAMES[c]}") for c in ids]
    fig.legend(handles=handles, loc="lower right", ncol=3, fontsize=8)
    if title:
        fig.suptitle(title)
    with atomic_path(Path(out_png)) as tmp:
        fig.savefig(tmp, format="png", dpi=80)
    plt.close(fig)
    return Path(out_png)


def inspect_dataset(dataset_dir: Path, out_png: Path | None, n_samples: int = 6) -> DatasetStats:
    reader = DatasetReader(dataset_dir)
    keys = reader.keys()
    stats = dataset_stats(iter(reader))
    if out_png is not None:
        pick = np.unique(np.linspace(0, len(keys) - 1, min(n_samples, len(keys))).round().astype(int))
        samples = [reader.get(keys[i]) for i in pick]
        contact_sheet(samples, out_png, title=f"{dataset_dir} ({stats.frames} frames)")
    return stats
