"""Benchmark group demo: `make demo`'s recipe from nothing in a fresh workdir, against its 15-minute
budget, with the test split's scores."""

from __future__ import annotations

import json
import resource
import sys
import time
from pathlib import Path

from .common import case, group, peak_rss_mb, run_one

DEMO_RECIPE = Path(__file__).resolve().parents[1] / "pipelines" / "demo.toml"


DEMO_BUDGET_S = 15 * 60.0
"""issue 15: the demo stays under 15 minutes on a 2-core CPU"""


@case("demo")
def _case_demo(name: str, work: Path) -> dict:
    """`make demo`'s recipe from nothing, in its own workdir under `work`: the wall time, the peak
    RSS of this process and its render workers, and the summary's test-split numbers."""
    import shutil

    from ..pipeline import run_recipe

    workdir = (work / "demo").resolve()
    shutil.rmtree(workdir, ignore_errors=True)
    t0 = time.perf_counter()
    run_recipe(DEMO_RECIPE, echo=lambda line: print(line, file=sys.stderr), workdir=workdir)
    seconds = time.perf_counter() - t0
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    summary = json.loads((workdir / "reports" / "summary" / "metrics.json").read_text())
    scores = {
        method: {k: m["images"][k] for k in ("abs_rel", "rmse", "delta1")}
        for method, m in summary["methods"].items()
    }
    return {"seconds": seconds, "peak_rss_mb": max(peak_rss_mb(), children), "scores": scores}


@group("demo")
def _demo_rows(work: Path) -> list[dict]:
    demo = run_one("demo", "demo", work)
    minutes, secs = divmod(demo["seconds"], 60)
    s = demo["scores"]

    def pair(method: str) -> str:
        return f"{s[method]['abs_rel']:.3f} / {s[method]['rmse']:.1f} m"

    return [
        {
            "what": "make demo from nothing (pipelines/demo.toml in a fresh workdir: four 2.4 km varied "
            "cities, renders, cnn, cgan and mae-full trained, evaluated; all cores)",
            "figure": f"{int(minutes)} min {secs:.0f} s, peak RSS {demo['peak_rss_mb']:.0f} MB; test split "
            f"abs_rel / rmse: cnn {pair('cnn: cnn (cnn)')}, cgan {pair('cgan: cgan (cgan)')}, "
            f"mae-full {pair('mae-full: mae-full (mae-full)')}",
            "reference": f"the budget, 15 min on a 2-core CPU; no-training baselines: per-pixel median "
            f"{pair('cnn: pixel-median')} (128x96), {pair('mae-full: pixel-median')} (60x18); "
            f"median {pair('cnn: median')}",
            "ratio": demo["seconds"] / DEMO_BUDGET_S,
            "target": "<= 1 (wall time / 15 min)",
            "pipeline": demo,
            "bare": {},
        }
    ]
