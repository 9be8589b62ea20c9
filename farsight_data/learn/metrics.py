"""Depth and semantic metrics, out to 1000 m.

On pixels with ground truth (> 0) and a positive prediction; ground-truth pixels whose prediction is
<= 0 are counted and excluded. Every depth metric is given both averaged over images (the papers'
convention) and pooled over pixels, overall and per true-depth range.

- abs_rel = mean |p - g| / g;  rmse = sqrt(mean (p - g)^2) in metres
- si_mse: Eigen's scale-invariant MSE, mean (log p - log g + alpha)^2 with alpha = mean(log g - log p)
  (the FarSight paper prints alpha without the logs, which is not scale invariant)
- si_log_rmse = sqrt(si_mse);  delta_k = fraction with max(p / g, g / p) < 1.25^k
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

RANGES_M = ((0.0, 10.0), (10.0, 100.0), (100.0, 250.0), (250.0, 500.0), (500.0, 1000.0))
NAMES = ("abs_rel", "rmse", "si_mse", "si_log_rmse", "delta1", "delta2", "delta3")


def _metrics(p: np.ndarray, g: np.ndarray) -> dict[str, float]:
    p, g = p.astype(np.float64), g.astype(np.float64)
    d = np.log(p) - np.log(g)
    si = float(np.mean((d - d.mean()) ** 2))
    ratio = np.maximum(p / g, g / p)
    return {
        "abs_rel": float(np.mean(np.abs(p - g) / g)),
        "rmse": float(np.sqrt(np.mean((p - g) ** 2))),
        "si_mse": si,
        "si_log_rmse": float(np.sqrt(si)),
        "delta1": float(np.mean(ratio < 1.25)),
        "delta2": float(np.mean(ratio < 1.25**2)),
        "delta3": float(np.mean(ratio < 1.25**3)),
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

    def add(self, pred: np.ndarray, truth: np.ndarray) -> None:
        has = truth > 0
        ok = has & (pred > 0)
        self.n_excluded += int((has & ~ok).sum())
        if not ok.any():
            self.n_images_without_pixels += 1
            return
        self.n_pixels += int(ok.sum())
        self.per_image.append(_metrics(pred[ok], truth[ok]))
        self.pred.append(pred[ok].astype(np.float32))
        self.true.append(truth[ok].astype(np.float32))

    def result(self) -> dict:
        if not self.pred:
            return {"n_pixels": 0, "n_excluded_pred_le_0": self.n_excluded}
        p, g = np.concatenate(self.pred), np.concatenate(self.true)
        out = {
            "n_pixels": self.n_pixels,
            "n_images": len(self.per_image),
            "n_excluded_pred_le_0": self.n_excluded,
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
        return out

    def binned(self, edges: np.ndarray) -> dict[str, list[float]]:
        """RMSE and abs_rel per true-depth bin (for the plots)."""
        p, g = np.concatenate(self.pred), np.concatenate(self.true)
        idx = np.digitize(g, edges) - 1
        rmse, rel, count = [], [], []
        for b in range(len(edges) - 1):
            m = idx == b
            count.append(int(m.sum()))
            rmse.append(float(np.sqrt(np.mean((p[m] - g[m]) ** 2))) if m.any() else float("nan"))
            rel.append(float(np.mean(np.abs(p[m] - g[m]) / g[m])) if m.any() else float("nan"))
        return {"edges_m": edges.tolist(), "rmse": rmse, "abs_rel": rel, "n_pixels": count}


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
