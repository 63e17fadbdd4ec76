"""Scaling: time and peak memory against pixel count and number of lights.

Three stages: loading (16-bit PNG stacks in the DiLiGenT layout, written to an
ignored scratch folder), estimation (the Lambertian methods and the default
rough model) and integration (every integrator the package offers). Each curve
gets the exponent b of a least-squares fit ``time = a * n^b`` on a log-log scale.

Peak memory is what :mod:`tracemalloc` sees allocated during the call beyond
its inputs (Python objects and numpy arrays, OpenCV's decoded images included;
not the C libraries' private buffers). It is measured in a separate run from the
timing, because tracing slows Python down.
"""

from __future__ import annotations

import gc
import shutil
import tracemalloc

import numpy as np

from benchmarks.common import (RESULTS, Deadline, Method, Timeout, loglog_slope, rough_solver_available, time_limit,
                               timed)
from benchmarks.scenes import SceneSpec, build_scene

FULL = {"sides": [64, 128, 256, 512, 1024], "lights": [8, 16, 32, 64, 96], "fixed_lights": 32,
        "fixed_side": 256, "samples": 3, "limit_s": 120.0, "integration_sides": [64, 128, 256, 512, 1024],
        "budget_s": 450.0}
QUICK = {"sides": [32, 64, 96], "lights": [8, 32, 96], "fixed_lights": 16, "fixed_side": 48,
         "samples": 1, "limit_s": 20.0, "integration_sides": [32, 48, 64], "budget_s": 120.0}
CHEAP_S = 2.0


def measure(fn, samples: int, limit_s: float) -> dict:
    """Median wall time over ``samples`` calls (one call when it is slow) and the peak memory of one.

    Returns
    -------
    figures : dict
        ``status`` ("ok", "timeout", "error"), ``seconds`` (samples), ``time_s``
        (median), ``peak_mib``, ``message``.
    """
    out = {"status": "ok", "seconds": [], "message": None}
    try:
        with time_limit(limit_s):
            result, seconds = timed(fn)
        out["seconds"].append(seconds)
        del result
        while seconds < CHEAP_S and len(out["seconds"]) < samples:
            with time_limit(limit_s):
                result, seconds = timed(fn)
            out["seconds"].append(seconds)
            del result
        gc.collect()
        tracemalloc.start()
        try:
            with time_limit(limit_s * 3):  # tracing is slower
                result = fn()
            out["peak_mib"] = tracemalloc.get_traced_memory()[1] / 2**20
        finally:
            tracemalloc.stop()
        del result
    except Timeout as exc:
        out.update(status="timeout", message=str(exc))
    except Exception as exc:  # a stage that cannot run at this size is recorded, not fatal
        out.update(status="error", message=f"{type(exc).__name__}: {exc}".splitlines()[0][:200])
    gc.collect()
    out["time_s"] = float(np.median(out["seconds"])) if out["seconds"] and out["status"] == "ok" else None
    return out


def _curve(label: str, xs, figures: list[dict], x_name: str) -> dict:
    ok = [(x, f) for x, f in zip(xs, figures) if f["status"] == "ok"]
    return {"label": label, "x_name": x_name, "x": list(xs), "points": figures,
            "time_exponent": loglog_slope([x for x, _ in ok], [f["time_s"] for _, f in ok]),
            "time_exponent_large": loglog_slope([x for x, _ in ok[-3:]], [f["time_s"] for _, f in ok[-3:]])
            if len(ok) >= 3 else None,
            "memory_exponent": loglog_slope([x for x, _ in ok], [f.get("peak_mib") for _, f in ok])}


def _write_stack(folder, built) -> None:
    from photostereo.io import write_diligent

    stack = built.stack
    raw = np.round(np.clip(stack.images, 0, 1) * 65535).astype(np.uint16)
    write_diligent(folder, raw, stack.light_directions, stack.light_intensities, stack.mask,
                   np.nan_to_num(stack.normals_gt))


def _estimation_methods() -> list[Method]:
    out = [Method("lambertian"), Method("lambertian-robust")]
    if rough_solver_available():
        out.append(Method("oren-nayar"))
    return out


def _grow(label, xs, make_fn, samples, limit_s, x_name, progress, deadline: Deadline) -> dict:
    """Measure ``make_fn(x)()`` at each x, stopping after the first timeout (larger only take longer)."""
    figures = []
    for x in xs:
        if figures and figures[-1]["status"] in ("timeout", "skipped") or deadline.expired():
            why = "the section's time budget ran out" if deadline.expired() else "a smaller size timed out"
            figures.append({"status": "skipped", "message": why, "seconds": [], "time_s": None})
            continue
        figures.append(measure(make_fn(x), samples, deadline.limit(limit_s)))
        seconds = figures[-1]["time_s"]
        progress(f"  {label} at {x_name} {x}: {figures[-1]['status']}"
                 + ("" if seconds is None else f" {seconds:.3f} s"))
    return _curve(label, xs, figures, x_name)


def run(quick: bool = False, progress=print) -> dict:
    """The scaling section.

    Returns
    -------
    results : dict
        ``config`` and ``curves``: ``loading``, ``estimation`` and
        ``integration``, each a list of curves against ``pixels`` or ``lights``.
    """
    from photostereo.integrate import METHODS as INTEGRATORS
    from photostereo.integrate import integrate
    from photostereo.io import load_stack

    cfg = QUICK if quick else FULL
    scratch = RESULTS / "tmp" / "scaling"
    shutil.rmtree(scratch, ignore_errors=True)
    samples, limit = cfg["samples"], cfg["limit_s"]
    deadline = Deadline(cfg["budget_s"])
    curves: dict[str, list] = {"loading": [], "estimation": [], "integration": []}

    by_side = {s: build_scene(SceneSpec(size=s, lights=cfg["fixed_lights"])) for s in cfg["sides"]}
    by_lights = {k: build_scene(SceneSpec(size=cfg["fixed_side"], lights=k)) for k in cfg["lights"]}
    pixels = [int(by_side[s].stack.mask.sum()) for s in cfg["sides"]]

    # loading
    loads = (("pixels", by_side, pixels, f"{cfg['fixed_lights']} lights"),
             ("lights", by_lights, cfg["lights"], f"{cfg['fixed_side']}x{cfg['fixed_side']} images"))
    for name, scenes, xs, fixed in loads:
        folders = {}
        for x, built in zip(xs, scenes.values()):
            folders[x] = scratch / f"{name}_{x}"
            _write_stack(folders[x], built)
        progress(f"scaling: loading against {name}")
        curves["loading"].append(_grow(f"load_stack, 16-bit PNG, {fixed}", xs,
                                       lambda x, f=folders: (lambda: load_stack(f[x])), samples, limit, name, progress, deadline))
    shutil.rmtree(scratch, ignore_errors=True)

    # estimation
    for method in _estimation_methods():
        method.estimate(by_side[cfg["sides"][0]].stack)  # warm-up: imports and caches
        progress(f"scaling: {method.label} against pixels and lights")
        stacks_px = dict(zip(pixels, (by_side[s].stack for s in cfg["sides"])))
        curves["estimation"].append(_grow(method.label, pixels, lambda x, m=method, st=stacks_px: (lambda: m.estimate(st[x])),
                                          samples, limit, "pixels", progress, deadline))
        stacks_k = {k: by_lights[k].stack for k in cfg["lights"]}
        curves["estimation"].append(_grow(method.label, cfg["lights"], lambda x, m=method, st=stacks_k: (lambda: m.estimate(st[x])),
                                          samples, limit, "lights", progress, deadline))

    # integration of the true normals (independent of the lights)
    isides = cfg["integration_sides"]
    surfaces = {s: (by_side[s].stack if s in by_side else build_scene(SceneSpec(size=s, lights=8)).stack) for s in isides}
    ipixels = [int(surfaces[s].mask.sum()) for s in isides]
    truth = {p: (np.nan_to_num(surfaces[s].normals_gt), surfaces[s].mask) for p, s in zip(ipixels, isides)}
    for method in INTEGRATORS:
        try:
            integrate(*truth[ipixels[0]], method=method)
        except Exception as exc:  # not implemented yet, or refuses this domain
            curves["integration"].append({"label": method, "x_name": "pixels", "x": ipixels, "points": [],
                                          "unavailable": f"{type(exc).__name__}: {exc}".splitlines()[0][:200]})
            continue
        progress(f"scaling: integrate {method} against pixels")
        curves["integration"].append(_grow(method, ipixels, lambda x, m=method: (lambda: integrate(*truth[x], method=m)),
                                           samples, limit, "pixels", progress, deadline))
    return {"config": {**cfg, "scene": "qualitative Oren-Nayar sphere, sigma 0.4, cone lights 45 deg, 0.2% noise",
                       "sphere_pixels": dict(zip(cfg["sides"], pixels))},
            "curves": curves}
