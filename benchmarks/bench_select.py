"""Model selection (``--model auto``): time saved and accuracy lost against always fitting the richest model.

On DiLiGenT-like renders (a sphere under the 96 grid lights, 16-bit, 0.1%
noise) whose reflectance needs more or less model -- Lambertian, qualitative
Oren-Nayar with one small or one large sigma, and two halves of different
sigma -- three estimators run side by side in one process:

* ``auto``: robust Lambertian, the decision on a grid of pixels, the chosen fit;
* ``richest``: qualitative Oren-Nayar with one sigma per pixel, always;
* ``chosen``: the model and roughness mode that auto chose, fitted directly
  (what auto would cost if the decision were free; regions excluded, since
  their map only exists after the decision).

Times are medians of interleaved repeats after a warm-up. ``time_saved_s`` is
richest minus auto; ``accuracy_lost_deg`` is auto's mean angular error minus
richest's (negative: auto is more accurate).

Usage: ``python -m benchmarks.bench_select [--quick] [--output FILE]``; the
section for BENCHMARKS.md is :func:`run` (and :func:`markdown` for its table).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.common import QUICK_RESULTS, RESULTS, machine_info, score, write_json

FULL = {"size": 256, "samples": 3}
QUICK = {"size": 48, "samples": 1}

SCENES = (
    ("lambertian", "lambertian", 0.0),
    ("oren-nayar sigma 0.1", "oren-nayar", 0.1),
    ("oren-nayar sigma 0.4", "oren-nayar", 0.4),
    ("halves sigma 0.2 / 0.6", "oren-nayar", (0.2, 0.6)),
)
"""(name, render model, sigma or (left, right) halves)."""


def build(size: int, model: str, sigma):
    """The stack of one scene (ground-truth normals included) and its roughness map."""
    from photostereo import synthetic

    if isinstance(sigma, tuple):
        cols = np.arange(size)[None, :] * np.ones((size, 1))
        rough = np.where(cols < size // 2, sigma[0], sigma[1])
    else:
        rough = float(sigma)
    scene = synthetic.render(synthetic.sphere((size, size)), synthetic.grid_lights(), model=model, roughness=rough,
                             albedo=0.7, noise=0.001, bit_depth=16, seed=1)
    return scene.to_stack(), rough


def _estimators(decision: dict | None) -> dict:
    """name -> (model, keyword arguments) of estimate_normals."""
    out = {"auto": ("auto", {}), "richest": ("oren-nayar", {"roughness_mode": "pixel"})}
    if decision is not None and decision["granularity"] != "region":
        model = decision["model"]
        out["chosen"] = (model, {} if decision["roughness_mode"] is None else
                         {"roughness_mode": decision["roughness_mode"]})
    return out


def _roughness_error(estimate, truth, mask) -> float | None:
    if estimate.roughness is None:
        return None
    truth_map = np.broadcast_to(truth, mask.shape)
    ok = estimate.valid & mask
    return float(np.mean(np.abs(estimate.roughness[ok] - truth_map[ok]))) if ok.any() else None


def run_scene(stack, truth_roughness, samples: int) -> dict:
    """The three estimators on one stack: figures, median times, the decision, and the differences."""
    from photostereo.estimate import estimate_normals

    first = estimate_normals(stack, "auto")
    selection = first.info["selection"]
    estimators = _estimators(selection["decision"])
    records = {name: {"model": model, **kw, "seconds": []} for name, (model, kw) in estimators.items()}
    records["auto"]["seconds"].append(first.info["timings"]["total"])
    estimates = {"auto": first}
    for name, (model, kw) in estimators.items():  # round-robin, so drifts of the machine hit all alike
        if name != "auto":
            t0 = time.perf_counter()
            estimates[name] = estimate_normals(stack, model, **kw)
            records[name]["seconds"].append(time.perf_counter() - t0)
    for _ in range(samples - 1):
        for name, (model, kw) in estimators.items():
            t0 = time.perf_counter()
            estimate_normals(stack, model, **kw)
            records[name]["seconds"].append(time.perf_counter() - t0)
    for name, record in records.items():
        est = estimates[name]
        figures = score(est, stack.mask, stack.normals_gt)
        record.update(time_s=float(np.median(record["seconds"])), mean_deg=figures["mean_deg"],
                      median_deg=figures["median_deg"], fitted=est.info["model"],
                      roughness_abs_error=_roughness_error(est, truth_roughness, stack.mask))
    auto, richest = records["auto"], records["richest"]
    candidates = [{k: c[k] for k in ("model", "granularity", "roughness_parameters", "delta_bic", "seconds")}
                  for c in selection["candidates"]]
    return {
        "pixels": int(stack.mask.sum()),
        "lights": int(stack.num_lights),
        "decision": selection["decision"],
        "summary": selection["summary"],
        "candidates": candidates,
        "selection_timings": selection["timings"],
        "estimators": records,
        "time_saved_s": richest["time_s"] - auto["time_s"],
        "time_ratio_auto_to_richest": auto["time_s"] / richest["time_s"],
        "accuracy_lost_deg": auto["mean_deg"] - richest["mean_deg"],
    }


def warm_up() -> None:
    """Compile and cache the kernels on a tiny scene, so that no timing pays for it."""
    from photostereo.estimate import estimate_normals

    stack, _ = build(24, "oren-nayar", (0.2, 0.6))
    for model, kw in (("auto", {}), ("oren-nayar", {"roughness_mode": "pixel"}), ("oren-nayar", {}),
                      ("lambertian-robust", {})):
        estimate_normals(stack, model, **kw)


def run(quick: bool = False, progress=print) -> dict:
    """The model-selection section.

    Returns
    -------
    results : dict
        ``config`` and ``scenes``: per scene, the :func:`run_scene` figures.
    """
    cfg = QUICK if quick else FULL
    warm_up()
    scenes = []
    for name, model, sigma in SCENES:
        stack, truth = build(cfg["size"], model, sigma)
        progress(f"model selection: {name}, {int(stack.mask.sum())} pixels")
        scenes.append({"name": name, "render_model": model,
                       "sigma": list(sigma) if isinstance(sigma, tuple) else sigma,
                       **run_scene(stack, truth, cfg["samples"])})
    return {"config": {**cfg, "lights": "96 DiLiGenT-like grid", "noise": 0.001, "bit_depth": 16},
            "scenes": scenes}


def markdown(results: dict) -> str:
    """A table of :func:`run`'s results for BENCHMARKS.md."""
    lines = ["| scene | auto chose | auto s | richest s | chosen-direct s | saved s | auto mean deg | "
             "richest mean deg | accuracy lost deg |",
             "|---|---|---|---|---|---|---|---|---|"]
    for s in results["scenes"]:
        e = s["estimators"]
        d = s["decision"]
        chose = d["model"] if d["roughness_mode"] is None else f"{d['model']} {d['roughness_mode']}"
        direct = f"{e['chosen']['time_s']:.2f}" if "chosen" in e else "-"
        lines.append(f"| {s['name']} | {chose} | {e['auto']['time_s']:.2f} | {e['richest']['time_s']:.2f} | "
                     f"{direct} | {s['time_saved_s']:+.2f} | {e['auto']['mean_deg']:.3f} | "
                     f"{e['richest']['mean_deg']:.3f} | {s['accuracy_lost_deg']:+.3f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small images, one timing each")
    parser.add_argument("--output", metavar="FILE", help="JSON file (default: benchmarks/results/select.json)")
    args = parser.parse_args(argv)
    results = {"machine": machine_info(), **run(quick=args.quick, progress=lambda m: print(m, file=sys.stderr))}
    path = args.output or (QUICK_RESULTS if args.quick else RESULTS) / "select.json"
    write_json(Path(path), results)
    print(markdown(results))
    print(f"results written to {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
