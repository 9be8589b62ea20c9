"""Depth and semantic metrics, out to 1000 m.

On pixels with ground truth (> 0) and a positive prediction; ground-truth pixels whose prediction is
<= 0 are counted and excluded. Every depth metric is given both averaged over images (the papers'
convention) and pooled over pixels, overall and per true-depth range.

- abs_rel = mean |p - g| / g;  rmse = sqrt(mean (p - g)^2) in metres
- si_mse: Eigen's scale-invariant MSE, mean (log p - log g + alpha)^2 with alpha = mean(log g - log p)
  (the FarSight paper prints alpha without the logs, which is not scale invariant)
- si_log_rmse = sqrt(si_mse);  delta_k = fraction with max(p / g, g / p) < 1.25^k
- sq_rel = mean (p - g)^2 / g;  rmse_log = sqrt(mean (log p - log g)^2);  log10 = mean |log10 p - log10 g|
- silog = 100 sqrt(mean(e^2) - mean(e)^2), e = log p - log g: KITTI's ranking metric (100 si_log_rmse)
- within10, within25 = fraction with |p - g| / g < 0.10 (0.25): the far-field figures (FAR_BANDS), where
  "right to within a tenth" says more than delta1's asymmetric 1.25 ratio

Depth ranges: the bands RANGES_M (0-10, 10-100, 100-250, 250-500, 500-1000 m: each true depth in one),
and the field's cumulative caps RANGE_CAPS_M ("0-80" as KITTI, "0-250" as DDAD: every pixel nearer
than the cap), so a figure can sit next to published ones.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

RANGES_M = ((0.0, 10.0), (10.0, 100.0), (100.0, 250.0), (250.0, 500.0), (500.0, 1000.0))
RANGE_CAPS_M = (80.0, 250.0)
"""cumulative ranges 0 to the cap, reported as "0-80" and "0-250" beside the bands"""
FAR_BANDS = ("250-500", "500-1000")
"""the bands of RANGES_M beyond a depth sensor's reach: report.md and the summary show their
within10 and within25 first"""
NAMES = (
    "abs_rel",
    "sq_rel",
    "rmse",
    "rmse_log",
    "log10",
    "silog",
    "si_mse",
    "si_log_rmse",
    "delta1",
    "delta2",
    "delta3",
    "within10",
    "within25",
)


def _metrics(p: np.ndarray, g: np.ndarray) -> dict[str, float]:
    p, g = p.astype(np.float64), g.astype(np.float64)
    d = np.log(p) - np.log(g)
    si = float(np.mean((d - d.mean()) ** 2))
    ratio = np.maximum(p / g, g / p)
    return {
        "abs_rel": float(np.mean(np.abs(p - g) / g)),
        "sq_rel": float(np.mean((p - g) ** 2 / g)),
        "rmse": float(np.sqrt(np.mean((p - g) ** 2))),
        "rmse_log": float(np.sqrt(np.mean(d**2))),
        "log10": float(np.mean(np.abs(np.log10(p) - np.log10(g)))),
        "silog": 100.0 * float(np.sqrt(max(np.mean(d**2) - np.mean(d) ** 2, 0.0))),
        "si_mse": si,
        "si_log_rmse": float(np.sqrt(si)),
        "delta1": float(np.mean(ratio < 1.25)),
        "delta2": float(np.mean(ratio < 1.25**2)),
        "delta3": float(np.mean(ratio < 1.25**3)),
        "within10": float(np.mean(np.abs(p - g) < 0.10 * g)),
        "within25": float(np.mean(np.abs(p - g) < 0.25 * g)),
    }


@dataclass
class DepthAccumulator:
    """Collects (prediction, truth) image pairs and reports per-image and per-pixel metrics."""

    per_image: list[dict[str, float]] = field(default_factory=list)
    pred: list[np.ndarray] = field(default_factory=list)
    true: list[np.ndarray] = field(default_factory=list)
    n_pixels: int = 0
    n_excluded: int = 0
    n_images_without_pixels: int = 0
    n_without_truth: int = 0
    """pixels with no ground truth (sky; in source frames also where the city has no surface or the
    photo disagrees with it): masked, never scored"""
    n_seen: int = 0

    def add(self, pred: np.ndarray, truth: np.ndarray) -> None:
        has = truth > 0
        ok = has & (pred > 0)
        self.n_seen += int(truth.size)
        self.n_without_truth += int((~has).sum())
        self.n_excluded += int((has & ~ok).sum())
        if not ok.any():
            self.n_images_without_pixels += 1
            return
        self.n_pixels += int(ok.sum())
        self.per_image.append(_metrics(pred[ok], truth[ok]))
        self.pred.append(pred[ok].astype(np.float32))
        self.true.append(truth[ok].astype(np.float32))

    def result(self) -> dict:
        masked = {
            "n_pixels_without_truth": self.n_without_truth,
            "masked_share": self.n_without_truth / self.n_seen if self.n_seen else None,
        }
        if not self.pred:
            return {"n_pixels": 0, "n_excluded_pred_le_0": self.n_excluded, **masked}
        p, g = np.concatenate(self.pred), np.concatenate(self.true)
        out = {
            "n_pixels": self.n_pixels,
            "n_images": len(self.per_image),
            "n_excluded_pred_le_0": self.n_excluded,
            **masked,
            "images_without_valid_pixels": self.n_images_without_pixels,
            "averaging": {
                "images": "mean of per-image metrics (the papers)",
                "pixels": "pooled over all pixels",
            },
            "images": {k: float(np.mean([m[k] for m in self.per_image])) for k in NAMES},
            "pixels": _metrics(p, g),
            "ranges": {},
        }
        for lo, hi in RANGES_M:
            m = (g >= lo) & (g < hi) if hi < RANGES_M[-1][1] else (g >= lo) & (g <= hi)
            out["ranges"][f"{lo:g}-{hi:g}"] = {
                "n_pixels": int(m.sum()),
                **(_metrics(p[m], g[m]) if m.any() else {}),
            }
        for cap in RANGE_CAPS_M:
            m = g <= cap
            out["ranges"][f"0-{cap:g}"] = {
                "n_pixels": int(m.sum()),
                "cumulative": True,
                **(_metrics(p[m], g[m]) if m.any() else {}),
            }
        return out

    def binned(self, edges: np.ndarray) -> dict[str, list[float]]:
        """RMSE, abs_rel, delta1, within10 and within25 per true-depth bin (for the plots); NaN
        where a bin is empty."""
        p, g = np.concatenate(self.pred), np.concatenate(self.true)
        idx = np.digitize(g, edges) - 1
        keys = ("rmse", "abs_rel", "delta1", "within10", "within25")
        out: dict[str, list] = {k: [] for k in keys}
        count = []
        for b in range(len(edges) - 1):
            m = idx == b
            count.append(int(m.sum()))
            scores = _metrics(p[m], g[m]) if m.any() else {}
            for k in keys:
                out[k].append(scores.get(k, float("nan")))
        return {"edges_m": edges.tolist(), **out, "n_pixels": count}


def semantic_metrics(pred: np.ndarray, truth: np.ndarray, classes=(0, 1, 2, 3, 4)) -> dict:
    """Pixel accuracy, per-class accuracy and IoU, mean IoU (truth 255 = unknown is ignored)."""
    m = truth != 255
    p, t = pred[m], truth[m]
    out = {"pixel_accuracy": float(np.mean(p == t)) if t.size else float("nan"), "classes": {}}
    ious = []
    for c in classes:
        tp = int(np.sum((p == c) & (t == c)))
        fp = int(np.sum((p == c) & (t != c)))
        fn = int(np.sum((p != c) & (t == c)))
        if tp + fn == 0:
            continue
        iou = tp / (tp + fp + fn)
        ious.append(iou)
        out["classes"][str(c)] = {"accuracy": tp / (tp + fn), "iou": iou}
    out["miou"] = float(np.mean(ious)) if ious else float("nan")
    return out
