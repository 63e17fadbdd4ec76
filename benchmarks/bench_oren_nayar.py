"""Speed of the Oren-Nayar solver on a DiLiGenT-size problem: 96 lights x 50,000 pixels.

Side by side in one process, on the same qualitative Oren-Nayar render (a sphere,
sigma 0.5 rad, 16-bit, 0.1% noise):

* Lambertian least squares, the pseudo-inverse ``pinv(L) @ I`` (the official
  DiLiGenT baseline, as :func:`fit_lambertian` without a mask computes it);
* the robust Lambertian fit that starts the rough solver;
* :func:`fit_oren_nayar`, qualitative model, one sigma for the scene;
* the per-pixel reference, ``scipy.optimize.least_squares`` (LM, numeric
  Jacobian) over (p, q, albedo) at the known sigma, on a subsample, extrapolated
  per pixel to all of them.

Timings are medians of repeats (the machine is shared). Memory: the peak of
Python-tracked allocations during the fit (tracemalloc; the compiled kernel's own
scratch, P x 24 doubles, is added), next to the size of the input.

Usage: ``python benchmarks/bench_oren_nayar.py [--pixels 50000] [--repeats 5]
[--reference-pixels 200] [--output FILE]``; prints the JSON and writes it to
``benchmarks/results/bench_oren_nayar.json`` unless ``--output`` says otherwise.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.common import machine_info, write_json  # noqa: E402
from photostereo.estimate.lambertian import fit_lambertian, fit_lambertian_robust  # noqa: E402
from photostereo.estimate.oren_nayar import fit_oren_nayar  # noqa: E402
from photostereo.reflectance import radiance  # noqa: E402
from photostereo.synthetic import grid_lights  # noqa: E402

SIGMA = 0.5
ALBEDO = 0.7
NOISE = 0.001
DARK = 0.002


def sphere_normals(count: int, seed: int = 0) -> np.ndarray:
    """(count, 3) sphere normals spread evenly over the disc out to 84 degrees."""
    rng = np.random.default_rng(seed)
    radius = np.sin(np.radians(84.0))
    xy = rng.uniform(-radius, radius, (2 * count, 2))
    xy = xy[np.hypot(xy[:, 0], xy[:, 1]) < radius][:count]
    return np.column_stack([xy, np.sqrt(1.0 - (xy**2).sum(axis=1))])


def render(normals, lights, seed=1):
    signal = radiance("oren-nayar", normals, lights, ALBEDO, SIGMA)
    rng = np.random.default_rng(seed)
    raw = np.clip(np.round((signal + rng.normal(0.0, NOISE, signal.shape)) * 65535), 0, 65535)
    intensities = (raw / 65535).astype(np.float32)
    return intensities, intensities > DARK


def median_time(fn, repeats):
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times)), [round(t, 4) for t in times], result


def angular_error_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0)))


def reference_fit(intensities, usable, lights, starts, albedo0):
    """Per-pixel scipy LM over (p, q, albedo) at the known sigma: the slow reference."""
    normals = np.empty_like(starts)
    for p in range(starts.shape[0]):
        used = usable[:, p]
        obs = intensities[used, p].astype(np.float64)
        ls = lights[used]

        def residuals(x):
            n = np.array([[-x[0], -x[1], 1.0]]) / np.sqrt(1.0 + x[0] ** 2 + x[1] ** 2)
            return radiance("oren-nayar", n, ls, x[2], SIGMA)[:, 0] - obs

        s = starts[p]
        sol = least_squares(residuals, [-s[0] / s[2], -s[1] / s[2], albedo0[p]], method="lm")
        normals[p] = np.array([-sol.x[0], -sol.x[1], 1.0]) / np.sqrt(1.0 + sol.x[0] ** 2 + sol.x[1] ** 2)
    return normals


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pixels", type=int, default=50_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--reference-pixels", type=int, default=200)
    parser.add_argument("--output", type=Path, default=REPO / "benchmarks" / "results" / "bench_oren_nayar.json")
    args = parser.parse_args(argv)

    lights = grid_lights()
    normals = sphere_normals(args.pixels)
    intensities, usable = render(normals, lights)

    # warm-up: compile (or load) the kernels and touch every code path once
    small = slice(0, 500)
    warm_init = fit_lambertian_robust(intensities[:, small], lights, usable[:, small])
    fit_oren_nayar(intensities[:, small], lights, usable[:, small], warm_init.normals, warm_init.albedo)

    t_pinv, pinv_runs, _ = median_time(lambda: np.linalg.pinv(lights) @ intensities, args.repeats)
    t_lamb, lamb_runs, lamb = median_time(lambda: fit_lambertian(intensities, lights), args.repeats)
    t_robust, robust_runs, robust = median_time(lambda: fit_lambertian_robust(intensities, lights, usable),
                                                args.repeats)
    init = np.where(robust.valid[:, None], robust.normals, [0.0, 0.0, 1.0])

    def rough_fit():
        return fit_oren_nayar(intensities, lights, usable, init, robust.albedo)

    t_on, on_runs, on = median_time(rough_fit, max(3, args.repeats // 2 + 1))
    # pinv once more after the rough fit, so that drift of the shared machine shows
    t_pinv_after, _, _ = median_time(lambda: np.linalg.pinv(lights) @ intensities, args.repeats)

    tracemalloc.start()
    rough_fit()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    kernel_scratch = args.pixels * 24 * 8

    sub = np.linspace(0, args.pixels - 1, args.reference_pixels).astype(int)
    start = time.perf_counter()
    ref_normals = reference_fit(intensities[:, sub], usable[:, sub], lights, init[sub], robust.albedo[sub])
    t_ref_per_pixel = (time.perf_counter() - start) / sub.size
    t_ref_all = t_ref_per_pixel * args.pixels

    result = {
        "problem": {"lights": int(lights.shape[0]), "pixels": int(args.pixels), "model": "oren-nayar",
                    "sigma_true": SIGMA, "noise": NOISE, "bit_depth": 16},
        "seconds": {
            "lambertian_pinv_matmul": t_pinv,
            "lambertian_pinv_matmul_after": t_pinv_after,
            "fit_lambertian_pinv": t_lamb,
            "fit_lambertian_robust": t_robust,
            "fit_oren_nayar": t_on,
            "fit_oren_nayar_stages": on.info["timings"],
            "reference_per_pixel": t_ref_per_pixel,
            "reference_extrapolated": t_ref_all,
        },
        "runs": {"pinv": pinv_runs, "fit_lambertian": lamb_runs, "robust": robust_runs, "oren_nayar": on_runs},
        "ratios": {
            "oren_nayar_over_fit_lambertian_pinv": t_on / t_lamb,
            "oren_nayar_over_pinv_matmul": t_on / min(t_pinv, t_pinv_after),
            "oren_nayar_plus_robust_init_over_fit_lambertian_pinv": (t_on + t_robust) / t_lamb,
            "reference_over_oren_nayar": t_ref_all / t_on,
            "targets": {"oren_nayar_over_lambertian_at_most": 10.0, "reference_over_oren_nayar_at_least": 100.0},
        },
        "accuracy": {
            "lambertian_mean_deg": float(np.nanmean(angular_error_deg(lamb.normals, normals))),
            "robust_lambertian_mean_deg": float(np.nanmean(angular_error_deg(robust.normals, normals))),
            "oren_nayar_mean_deg": float(np.nanmean(angular_error_deg(on.normals, normals))),
            "sigma_fitted": on.info["roughness"],
            "reference_vs_fast_max_deg": float(np.max(angular_error_deg(ref_normals, on.normals[sub]))),
            "iterations_mean": on.info["iterations_mean"],
            "roughness_iterations": on.info["roughness_iterations"],
            "converged_fraction": on.info["converged_pixels"] / args.pixels,
        },
        "memory_mib": {
            "input_float32": intensities.nbytes / 2**20,
            "fit_peak_traced": peak / 2**20,
            "fit_peak_with_kernel_scratch": (peak + kernel_scratch) / 2**20,
        },
        "machine": machine_info(),
    }
    try:
        import numba

        result["machine"]["numba"] = numba.__version__
        result["machine"]["numba_threads"] = numba.get_num_threads()
    except ImportError:
        result["machine"]["numba"] = None
    write_json(args.output, result)
    print(json.dumps(json.loads(args.output.read_text()), indent=1))
    return result


if __name__ == "__main__":
    main()
