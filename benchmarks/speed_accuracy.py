"""Speed against accuracy on synthetic rough spheres, sigma from 0 to 1 rad.

Every method (Lambertian, robust Lambertian, and each rough model with one
roughness for the scene at several iteration budgets and per pixel) runs on the
same renders: a sphere under 96 DiLiGenT-like grid lights, qualitative
Oren-Nayar reflectance, 16-bit, 0.1% noise. The real-data half of the chart
comes from :mod:`benchmarks.realdata`.
"""

from __future__ import annotations

from benchmarks.common import (Deadline, Method, add_timing_samples, finish_timing, methods, pareto_front,
                               run_method)
from benchmarks.scenes import SceneSpec, build_scene

FULL = {"size": 96, "sigmas": [0.0, 0.2, 0.4, 0.6, 0.8, 1.0], "budgets": [2, 5, 10], "samples": 3,
        "limit_s": 300.0, "budget_s": 600.0}
QUICK = {"size": 24, "sigmas": [0.0, 0.5, 1.0], "budgets": [3], "samples": 1, "limit_s": 60.0, "budget_s": 120.0}
CHEAP_S = 2.0
"""Methods faster than this are re-timed (interleaved) for a median; slower ones keep one timing."""


def scene_spec(size: int, sigma: float) -> SceneSpec:
    return SceneSpec(size=size, sigma=sigma, light_layout="grid", lights=96, noise=0.001)


def run_scene(stack, methods_: list[Method], samples: int, limit_s: float, normals_gt=None, eval_mask=None,
              deadline: Deadline | None = None) -> list[dict]:
    """Every method on one stack: figures, median times, ratios to Lambertian, Pareto flags.

    Each run is limited to ``limit_s`` and to what is left of ``deadline``.
    """
    deadline = deadline or Deadline(None)
    records = [run_method(m, stack, normals_gt, eval_mask, deadline.limit(limit_s)) for m in methods_]
    if not deadline.expired():
        add_timing_samples(records, methods_, stack, samples, CHEAP_S, deadline.limit(limit_s))
    finish_timing(records)
    if normals_gt is not None:
        flags = pareto_front([r["time_s"] if r["status"] == "ok" else float("nan") for r in records],
                             [r.get("mean_deg", float("nan")) for r in records])
        for r, f in zip(records, flags):
            r["pareto"] = f
    return records


def warm_up(methods_: list[Method]) -> None:
    """Run each method once on a tiny scene so that imports and caches do not count."""
    stack = build_scene(SceneSpec(size=12, lights=12)).stack
    for m in methods_:
        run_method(m, stack, limit_s=60.0)


def run(quick: bool = False, progress=print) -> dict:
    """The synthetic speed-accuracy section.

    Returns
    -------
    results : dict
        ``config`` and ``scenes``: per sigma, the :func:`run_scene` records.
    """
    cfg = QUICK if quick else FULL
    methods_ = methods(budgets=cfg["budgets"], pixel_mode=True)
    warm_up(methods_)
    deadline = Deadline(cfg["budget_s"])
    scenes, skipped = [], []
    for sigma in cfg["sigmas"]:
        if deadline.expired():
            skipped.append(sigma)
            continue
        built = build_scene(scene_spec(cfg["size"], sigma))
        progress(f"speed-accuracy: sigma = {sigma:.1f} rad, {int(built.stack.mask.sum())} pixels, {len(methods_)} methods")
        records = run_scene(built.stack, methods_, cfg["samples"], cfg["limit_s"], built.stack.normals_gt,
                            deadline=deadline)
        scenes.append({"name": f"sigma {sigma:.1f}", "sigma": sigma, "pixels": int(built.stack.mask.sum()),
                       "lights": int(built.stack.num_lights), "records": records})
    spec = scene_spec(cfg["size"], 0.0)
    return {"config": {**cfg, "render": "qualitative Oren-Nayar sphere, 96 grid lights, albedo 0.7",
                       "noise": spec.noise, "bit_depth": spec.bit_depth, "cheap_s": CHEAP_S},
            "scenes": scenes, "skipped_for_time": skipped}
