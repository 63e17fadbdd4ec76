"""Normal integration: time against pixel count per method, and per method on DiLiGenT.

Three sections, all in one process, one method after another:

* ``scaling``: Gaussian bumps on full square masks from 64^2 to 2048^2 pixels,
  every method (``lsq``, ``dct``, ``fc``, ``bilateral``); wall time (median of
  repeats for runs under a second) and CPU time. A method stops growing once one
  run passes 300 s. Log-log chart in ``integration_scaling.png``. The bumps
  are smooth, so ``bilateral`` stops after one reweighting step there: its curve is
  the cost of its set-up and three solves, not of a scene with discontinuities.
* ``lsq_612x512``: masked least squares on a full 612 x 512 mask (the issue's
  0.5 s goal).
* ``diligent``: the ground-truth normals of the ten DiLiGenT crops under
  $PHOTOSTEREO_DATA (``Normal_gt.mat``, ``mask.png``), every method; totals over
  the nine crops other than goblet, the set of the issue's reference figures
  (Cao et al.'s implementation, k = 2: 15.8 s; AMG-CG least squares: 1.43 s,
  both on one core of this machine), beside ours. Accuracy of ``bilateral``, so
  that its speed is compared at a known accuracy: the RMS difference (offset
  removed, relative to the height range) from a fully converged run of the same
  method (stopping tolerance 1e-6, each step solved to 1e-3 of its residual, the
  last solve to 1e-6). Accuracy against ground truth, for every method: the
  angle between the true normal and the normal of the height's one-sided slopes
  (per pixel and axis the one-sided difference nearer the true slope, so that a
  height that keeps a discontinuity is not charged for it), mean and median in
  degrees. Beside ours, in the same run, :mod:`benchmarks.bini_paper`: the
  method in the paper's own form (equations times ``n_z``, weights from height
  differences, SciPy CG with a Jacobi preconditioner), our stand-in for the
  authors' code, which we may not read and cannot install.
* ``ball_truth``: the one crop whose true height is known, a sphere (radius fitted
  to the normals, centre at the mask's centroid): RMSE of ``lsq``, ``bilateral``
  and its converged run, relative to the height range.

Run it with ``OPENBLAS_NUM_THREADS=1`` for the one-core figures the references
were measured with (the JSON records the setting under ``machine.blas_threads``).
* ``bilateral_sweep``: ``bilateral`` over the nine crops under a few settings
  (:data:`BILATERAL_SETTINGS`): total CPU time against the slope errors, charted
  in ``integration_bilateral_sweep.png`` with the paper's form beside them.
* ``steps``: three planes with jumps between them (the test scene, 2x larger);
  per-segment RMSE of ``lsq`` and ``bilateral`` after removing each segment's offset.

Usage: ``python -m benchmarks.bench_integration [--quick] [--output FILE]``.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.bini_paper import bini_paper
from benchmarks.common import QUICK_RESULTS, RESULTS, data_root, loglog_slope, machine_info, write_json
from photostereo.conventions import gradients_to_normals, normals_to_gradients, pixel_to_camera_xy
from photostereo.evaluate import angular_error
from photostereo.integrate import METHODS, integrate
from photostereo.integrate._multigrid import PairwiseLaplacian
from photostereo.synthetic import stepped_planes

DILIGENT_OBJECTS = ("ball", "cat", "pot1", "bear", "pot2", "buddha", "goblet", "reading", "cow", "harvest")
CONVERGED = {"tol": 1e-6, "max_iter": 200, "cg_step_reduction": 1e-3, "cg_maxiter": 200, "final_rtol": 1e-6}
"""Options of the fully converged ``bilateral`` runs that its accuracy is measured against."""
REFERENCE = {
    "bilateral_total_s": 15.8,
    "bilateral_per_object_s": {"cat": 1.38, "harvest": 5.73, "pot1": 2.54},
    "lsq_total_s": 1.43,
    "source": "issue 5: Cao et al.'s bilateral_normal_integration (k = 2, defaults) and a plain "
              "AMG-CG least squares, ground-truth normals of nine DiLiGenT crops, one core",
}


def measure(fn, repeat_below: float = 1.0, repeats: int = 3):
    """Run ``fn`` once, and ``repeats`` times in all if it took under ``repeat_below`` s.

    Returns ``(result, wall_median_s, cpu_median_s)`` (CPU time of this process, all threads).
    """
    walls, cpus, out = [], [], None
    for i in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
        if i == 0 and walls[0] >= repeat_below:
            break
    return out, statistics.median(walls), statistics.median(cpus)


def bumps(size: int):
    """(size, size, 3) normals of smooth Gaussian bumps whose widths scale with the grid."""
    rows, cols = np.mgrid[0:size, 0:size]
    x, y = pixel_to_camera_xy(rows, cols, size)
    u, v = x / size - 0.5, y / size - 0.5
    p = np.zeros((size, size))
    q = np.zeros((size, size))
    for bx, by, s, amplitude in [(-0.2, 0.1, 0.1, 0.15), (0.2, -0.15, 0.14, -0.1), (0.05, 0.25, 0.07, 0.06)]:
        g = amplitude * size * np.exp(-((u - bx) ** 2 + (v - by) ** 2) / (2 * s * s))
        p -= g * (u - bx) / (s * s) / size
        q -= g * (v - by) / (s * s) / size
    return gradients_to_normals(p, q)


def scaling(sizes, methods, max_seconds: float, progress=print) -> dict:
    records = []
    stopped: set[str] = set()
    for size in sizes:
        normals = bumps(size)
        mask = np.ones((size, size), bool)
        for method in methods:
            if method in stopped:
                records.append({"method": method, "side": size, "pixels": size * size,
                                "skipped": f"a smaller size took over {max_seconds:g} s"})
                continue
            (height, result), wall, cpu = measure(lambda: integrate(normals, mask, method=method))
            records.append({"method": method, "side": size, "pixels": size * size, "wall_s": wall,
                            "cpu_s": cpu, "iterations": result.iterations, "converged": result.converged})
            progress(f"  scaling {method:9s} {size:5d}^2: {wall:8.3f} s wall, {cpu:8.3f} s cpu, "
                     f"{result.iterations} iterations")
            if wall > max_seconds:
                stopped.add(method)
    slopes = {}
    for method in methods:
        done = [r for r in records if r["method"] == method and "wall_s" in r and r["pixels"] >= 256**2]
        slopes[method] = loglog_slope([r["pixels"] for r in done], [r["wall_s"] for r in done])
    return {"records": records, "loglog_slope_from_256": slopes}


def lsq_612x512(progress=print) -> dict:
    normals = bumps(612)[:512]
    mask = np.ones((512, 612), bool)
    (_, result), wall, cpu = measure(lambda: integrate(normals, mask, method="lsq"), repeat_below=1e9, repeats=5)
    progress(f"  lsq 612x512 full mask: {wall:.3f} s wall (median of 5), {cpu:.3f} s cpu, "
             f"{result.iterations} CG iterations")
    return {"pixels": 512 * 612, "wall_s": wall, "cpu_s": cpu, "iterations": result.iterations,
            "tolerance": result.tolerance, "goal_s": 0.5, "repeats": 5}


def load_diligent(root: Path, name: str):
    import cv2
    import scipy.io

    folder = root / "DiLiGenT" / "pmsData_crop" / f"{name}PNG"
    normals = scipy.io.loadmat(folder / "Normal_gt.mat")["Normal_gt"].astype(np.float64)
    mask = cv2.imread(str(folder / "mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    # pot2 has zero-length normals inside its mask; they integrate as flat.
    normals[mask & (np.linalg.norm(normals, axis=2) == 0)] = (0.0, 0.0, 1.0)
    return np.where(mask[..., None], normals, 0.0), mask


def relative_rms(height, other, mask) -> float:
    """RMS of ``height - other`` on the mask after removing its mean, over the range of ``other``."""
    d = height[mask].astype(np.float64) - other[mask]
    return float(np.sqrt(np.mean((d - d.mean()) ** 2)) / np.ptp(other[mask]))


def slope_error_deg(height, normals, mask) -> dict:
    """Angle between ``normals`` and the normals of ``height``'s slopes, in degrees, two ways.

    ``one_sided_*``: per pixel and axis, of the two one-sided differences (toward
    each neighbour in the mask) the one nearer the true slope, so that a kept
    discontinuity costs nothing and a smoothed one costs on both sides; it favours
    a height that fits one side exactly over one that splits a curvature between
    both. ``central_*``: central differences where both neighbours are in the mask;
    a kept discontinuity costs here, which the median mostly ignores. Pixels
    without the neighbours a measure needs are left out of it.

    ``height`` (H, W) float, NaN outside; ``normals`` (H, W, 3) float unit;
    ``mask`` (H, W) bool. Returns means and medians over the pixels.
    """
    p, q = normals_to_gradients(normals, min_nz=1e-3)
    z = np.where(mask, height.astype(np.float64), np.nan)
    along_x = z[:, 1:] - z[:, :-1]  # toward +x (right)
    along_y = z[:-1, :] - z[1:, :]  # toward +y (up, row 0)
    nan_col = np.full((z.shape[0], 1), np.nan)
    nan_row = np.full((1, z.shape[1]), np.nan)
    right, left = np.hstack([along_x, nan_col]), np.hstack([nan_col, along_x])
    up, down = np.vstack([along_y, nan_row]), np.vstack([nan_row, along_y])

    def nearer(a, b, truth):
        da = np.where(np.isnan(a), np.inf, np.abs(a - truth))
        db = np.where(np.isnan(b), np.inf, np.abs(b - truth))
        return np.where(da <= db, a, b)

    def angles(sx, sy):
        valid = mask & np.isfinite(sx) & np.isfinite(sy)
        return angular_error(gradients_to_normals(sx, sy), normals, valid)[valid]

    one_sided = angles(nearer(right, left, p), nearer(up, down, q))
    central = angles(0.5 * (right + left), 0.5 * (up + down))
    return {"one_sided_mean": float(one_sided.mean()), "one_sided_median": float(np.median(one_sided)),
            "central_mean": float(central.mean()), "central_median": float(np.median(central))}


ACCURACY_KEYS = ("one_sided_mean", "one_sided_median", "central_mean", "central_median")


def diligent(root: Path | None, methods, progress=print, converged_runs: bool = True,
             paper_form: bool = True) -> dict:
    if root is None or not (root / "DiLiGenT" / "pmsData_crop").is_dir():
        return {"skipped": "DiLiGenT crops not found (set PHOTOSTEREO_DATA)"}
    objects = []
    for name in DILIGENT_OBJECTS:
        normals, mask = load_diligent(root, name)
        entry = {"object": name, "size": list(mask.shape), "pixels": int(mask.sum())}
        for method in methods:
            (height, result), wall, cpu = measure(lambda: integrate(normals, mask, method=method), repeats=1)
            entry[method] = {"wall_s": wall, "cpu_s": cpu, "iterations": result.iterations,
                             "converged": result.converged, "residual": result.residual,
                             "slope_error_deg": slope_error_deg(height, normals, mask)}
            if method == "bilateral":
                entry[method]["reference_s"] = REFERENCE["bilateral_per_object_s"].get(name)
                if converged_runs:
                    converged, _ = integrate(normals, mask, method="bilateral", **CONVERGED)
                    entry[method]["vs_converged_rms_rel"] = relative_rms(height, converged, mask)
        if paper_form:
            (height, info), wall, cpu = measure(lambda: bini_paper(normals, mask), repeats=1)
            entry["paper_form"] = {"wall_s": wall, "cpu_s": cpu, "iterations": info["steps"],
                                   "cg_iterations": info["cg_iterations"],
                                   "slope_error_deg": slope_error_deg(height, normals, mask)}
        objects.append(entry)
        progress(f"  diligent {name:8s} " + "  ".join(
            f"{m} {entry[m]['wall_s']:.2f} s ({entry[m]['iterations']} it, "
            f"{entry[m]['slope_error_deg']['one_sided_mean']:.2f}/{entry[m]['slope_error_deg']['central_median']:.2f} deg)"
            for m in (*methods, "paper_form") if m in entry)
            + (f"  bilateral vs converged {entry['bilateral']['vs_converged_rms_rel']:.2%}"
               if "vs_converged_rms_rel" in entry.get("bilateral", {}) else ""))
    nine = [o for o in objects if o["object"] != "goblet"]
    timed = list(methods) + (["paper_form"] if paper_form else [])
    totals = {m: {"wall_s": sum(o[m]["wall_s"] for o in nine), "cpu_s": sum(o[m]["cpu_s"] for o in nine),
                  "objects": len(nine),
                  "slope_error_deg_mean_over_objects": {
                      key: statistics.mean(o[m]["slope_error_deg"][key] for o in nine) for key in ACCURACY_KEYS}}
              for m in timed}
    ours = totals.get("bilateral", {})
    summary = {}
    if ours:
        # No ratio to the reference: it was measured elsewhere, not side by side with ours.
        summary = {"bilateral_cpu_s": ours["cpu_s"], "bilateral_wall_s": ours["wall_s"],
                   "reference_bilateral_s": REFERENCE["bilateral_total_s"]}
        if paper_form:
            paper = totals["paper_form"]
            summary.update({
                "paper_form_cpu_s": paper["cpu_s"], "speedup_cpu_vs_paper_form": paper["cpu_s"] / ours["cpu_s"],
                "speedup_wall_vs_paper_form": paper["wall_s"] / ours["wall_s"],
                "objects_as_accurate_as_paper_form": {
                    key: sum(o["bilateral"]["slope_error_deg"][key] <= o["paper_form"]["slope_error_deg"][key]
                             for o in nine) for key in ACCURACY_KEYS}})
        errors = [o["bilateral"].get("vs_converged_rms_rel") for o in nine]
        if all(e is not None for e in errors):
            summary["vs_converged_rms_rel_max"] = max(errors)
            summary["vs_converged_rms_rel_median"] = statistics.median(errors)
    return {"objects": objects, "totals_nine_without_goblet": totals, "bilateral_summary": summary,
            "reference": REFERENCE}


def ball_truth(root: Path | None, progress=print) -> dict:
    if root is None or not (root / "DiLiGenT" / "pmsData_crop").is_dir():
        return {"skipped": "DiLiGenT crops not found (set PHOTOSTEREO_DATA)"}
    normals, mask = load_diligent(root, "ball")
    rows, cols = np.nonzero(mask)
    x, y = cols - cols.mean(), rows.mean() - rows
    n = normals[rows, cols]
    inner = n[:, 2] > 0.3
    # On a sphere n_xy = (x, y) / radius: fit the radius by least squares.
    radius = float(np.sum(x[inner] * n[inner, 0] + y[inner] * n[inner, 1]) / np.sum(n[inner, :2] ** 2))
    truth = np.full(mask.shape, np.nan)
    truth[rows, cols] = np.sqrt(np.maximum(radius**2 - x**2 - y**2, 0.0))
    out = {"radius_px": radius}
    for label, options in (("lsq", {"method": "lsq"}), ("bilateral", {"method": "bilateral"}),
                           ("bilateral_converged", {"method": "bilateral", **CONVERGED})):
        height, _ = integrate(normals, mask, **options)
        out[f"{label}_rmse_rel"] = relative_rms(height, truth, mask)
    out["paper_form_rmse_rel"] = relative_rms(bini_paper(normals, mask)[0], truth, mask)
    progress("  ball against its sphere: " + ", ".join(f"{k} {v:.2%}" for k, v in out.items() if k != "radius_px"))
    return out


def steps(progress=print) -> dict:
    h, w = 96, 144
    planes = [(0.3, 0.1, 0.0), (-0.3, 1.1, 30.0), (0.2, -0.4, -10.0)]
    surface, segment = stepped_planes((h, w), planes, [48, 96])
    z, normals, mask = surface.height, surface.normals, surface.mask
    out = {"shape": [h, w], "planes_p_q_offset": planes}
    for method in ("lsq", "bilateral"):
        (height, result), wall, _ = measure(lambda: integrate(normals, mask, method=method), repeats=1)
        rmse = []
        for k in range(3):
            d = (height - z)[segment == k]
            rmse.append(float(np.sqrt(np.mean((d - d.mean()) ** 2))))
        out[method] = {"segment_rmse_px": rmse, "wall_s": wall, "iterations": result.iterations}
        progress(f"  steps {method:9s}: per-segment RMSE {np.round(rmse, 3).tolist()} px")
    return out


BILATERAL_SETTINGS = {
    "default": {},
    "step reduction 0.3": {"cg_step_reduction": 0.3},
    "tol 6e-4": {"tol": 6e-4},
    "tol 1.5e-3": {"tol": 1.5e-3},
    "no grazing weights": {"grazing_nz": 0.0},
    "scaled V-cycle, tol 6e-4": {"cycle": 1, "tol": 6e-4},
}
"""Settings of ``bilateral`` in the speed-accuracy sweep (changes from the defaults).
``cycle`` is not an option of ``bilateral`` but the compiled cycle of its multigrid
(:attr:`photostereo.integrate._multigrid.PairwiseLaplacian.compiled_cycle`); ``scaled
V-cycle, tol 6e-4``: the default before the K-cycle replaced it."""


@contextlib.contextmanager
def compiled_cycle(cycle: int | None):
    """Run ``bilateral`` with another cycle of its multigrid (None: the default)."""
    saved = PairwiseLaplacian.compiled_cycle
    PairwiseLaplacian.compiled_cycle = saved if cycle is None else cycle
    try:
        yield
    finally:
        PairwiseLaplacian.compiled_cycle = saved


def bilateral_sweep(root: Path | None, progress=print) -> dict:
    """Total CPU time over the nine crops against the slope error, per setting."""
    if root is None or not (root / "DiLiGenT" / "pmsData_crop").is_dir():
        return {"skipped": "DiLiGenT crops not found (set PHOTOSTEREO_DATA)"}
    crops = [(name, *load_diligent(root, name)) for name in DILIGENT_OBJECTS if name != "goblet"]
    out = {}
    for label, options in BILATERAL_SETTINGS.items():
        cpu, errors = 0.0, []
        keywords = {key: value for key, value in options.items() if key != "cycle"}
        with compiled_cycle(options.get("cycle")):
            for _, normals, mask in crops:
                c0 = time.process_time()
                height, _ = integrate(normals, mask, method="bilateral", **keywords)
                cpu += time.process_time() - c0
                errors.append(slope_error_deg(height, normals, mask))
        out[label] = {"options": options, "cpu_s": cpu,
                      **{key: statistics.mean(e[key] for e in errors) for key in ACCURACY_KEYS}}
        progress(f"  sweep {label:40s} {cpu:6.2f} s CPU, one-sided mean {out[label]['one_sided_mean']:.3f}, "
                 f"central median {out[label]['central_median']:.3f} deg")
    return out


def sweep_chart(sweep: dict, paper: dict | None, path: Path) -> str:
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for ax, key in zip(axes, ("one_sided_mean", "central_median")):
        # Settings far off the default's error are drawn at the top edge (value in
        # the legend), so that the cluster near the default stays readable; points
        # carry numbers, the legend says which setting each is.
        top = 1.06 * sweep["default"][key]
        for number, (label, entry) in enumerate(sweep.items(), start=1):
            off_scale = entry[key] > top
            y = top if off_scale else entry[key]
            ax.plot(entry["cpu_s"], y, "^" if off_scale else "o", color="C3" if label == "default" else "C0")
            ax.annotate(str(number), (entry["cpu_s"], y), fontsize=7, xytext=(3, 3), textcoords="offset points")
            ax.plot([], [], " ", label=f"{number}: {label}" + (f" ({entry[key]:.2f}, off scale)" if off_scale else ""))
        if paper:
            ax.plot(paper["cpu_s"], paper[key], "s", color="C2")
            ax.annotate("paper's form (SciPy)", (paper["cpu_s"], paper[key]), fontsize=7, xytext=(4, 2),
                        textcoords="offset points")
        ax.axvline(REFERENCE["bilateral_total_s"], color="grey", ls="--", lw=0.8,
                   label=f"Cao et al.'s code, {REFERENCE['bilateral_total_s']} s (issue 5)")
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xticks([2, 3, 5, 10, 20, 50])
        ax.set_ylim(top=top * 1.02)
        ax.set_xlabel("CPU time over nine DiLiGenT crops [s]")
        ax.set_ylabel(f"slope error, {key.replace('_', ' ')} [deg]")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="upper right", fontsize=7)
    fig.suptitle("Bilateral integration: speed against accuracy (errors: mean over the crops)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)


def chart(scaling_results: dict, path: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for method in METHODS:
        done = [r for r in scaling_results["records"] if r["method"] == method and "wall_s" in r]
        if done:
            ax.loglog([r["pixels"] for r in done], [r["wall_s"] for r in done], "o-", label=method)
    ax.set_xlabel("pixels (full square mask)")
    ax.set_ylabel("wall time [s]")
    ax.set_title("Normal integration: time against size")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)


def run(quick: bool = False, progress=print, chart_path: Path | None = None) -> dict:
    sizes = (64, 128, 256) if quick else (64, 128, 256, 512, 1024, 2048)
    max_seconds = 20.0 if quick else 300.0
    results = {"machine": machine_info(), "quick": quick}
    progress("scaling")
    results["scaling"] = scaling(sizes, METHODS, max_seconds, progress)
    progress("lsq at 612 x 512")
    results["lsq_612x512"] = lsq_612x512(progress)
    progress("steps")
    results["steps"] = steps(progress)
    if not quick:
        progress("DiLiGenT")
        results["diligent"] = diligent(data_root(), METHODS, progress)
        progress("ball against the true sphere")
        results["ball_truth"] = ball_truth(data_root(), progress)
        progress("bilateral: speed against accuracy")
        results["bilateral_sweep"] = bilateral_sweep(data_root(), progress)
    if chart_path is not None:
        results["chart"] = chart(results["scaling"], chart_path)
        sweep = results.get("bilateral_sweep", {})
        if sweep and "skipped" not in sweep:
            paper = results["diligent"].get("totals_nine_without_goblet", {}).get("paper_form")
            paper_point = None if paper is None else {"cpu_s": paper["cpu_s"], **paper["slope_error_deg_mean_over_objects"]}
            results["sweep_chart"] = sweep_chart(sweep, paper_point,
                                                 chart_path.with_name("integration_bilateral_sweep.png"))
    return results


def markdown(result: dict) -> str:
    """The report's section for this script's JSON (read by benchmarks/report.py)."""
    lines = []
    machine = result.get("machine", {})
    lines.append(f"BLAS threads: {machine.get('blas_threads')}, load average {machine.get('load_average')}.")
    lsq = result.get("lsq_612x512")
    if lsq:
        lines.append(f"\nMasked least squares, 612 x 512 full mask: {lsq['wall_s']:.3f} s wall (median of "
                     f"{lsq.get('repeats', 5)}), {lsq['cpu_s']:.3f} s CPU, {lsq['iterations']} CG iterations; goal "
                     f"{lsq['goal_s']} s.")
    dil = result.get("diligent", {})
    if dil.get("objects"):
        methods = [m for m in (*METHODS, "paper_form") if m in dil["objects"][0]]
        lines.append("\nSeconds of CPU time, and in brackets the slope error against the true normals in "
                     "degrees, one-sided mean / central median (`slope_error_deg` in the script). `paper_form`: the "
                     "paper's form of bilateral integration, our SciPy stand-in for the authors' code.")
        lines.append("\n| object | pixels | " + " | ".join(f"{m} s (deg)" for m in methods)
                     + " | bilateral steps | bilateral vs converged | Cao et al. s |")
        lines.append("|" + "---|" * (len(methods) + 5))
        for o in dil["objects"]:
            b = o.get("bilateral", {})
            vs = b.get("vs_converged_rms_rel")
            ref = b.get("reference_s")
            lines.append(f"| {o['object']} | {o['pixels']} | "
                         + " | ".join(f"{o[m]['cpu_s']:.2f} ({o[m]['slope_error_deg']['one_sided_mean']:.2f} / "
                                      f"{o[m]['slope_error_deg']['central_median']:.2f})" for m in methods)
                         + f" | {b.get('iterations', '–')} | {'–' if vs is None else f'{vs:.2%}'} | "
                         + ("–" if ref is None else f"{ref:.2f}") + " |")
        totals = dil["totals_nine_without_goblet"]
        lines.append("| **nine (no goblet)** | | "
                     + " | ".join(f"{totals[m]['cpu_s']:.2f} ({totals[m]['slope_error_deg_mean_over_objects']['one_sided_mean']:.2f}"
                                  f" / {totals[m]['slope_error_deg_mean_over_objects']['central_median']:.2f})"
                                  for m in methods)
                     + f" | | | {dil['reference']['bilateral_total_s']:.1f} |")
        summary = dil.get("bilateral_summary", {})
        if summary:
            lines.append(f"\nBilateral over the nine: {summary['bilateral_cpu_s']:.2f} s CPU "
                         f"({summary['bilateral_wall_s']:.2f} s wall); the 15.8 s quoted for Cao et al.'s code in an "
                         f"earlier issue was measured elsewhere, not side by side, so no speed-up is given from it "
                         f"(the side-by-side comparison is with the paper's form below); RMS difference from fully "
                         f"converged runs, "
                         f"relative to the height range: median {summary.get('vs_converged_rms_rel_median', float('nan')):.2%}, "
                         f"worst {summary.get('vs_converged_rms_rel_max', float('nan')):.2%}.")
            if "paper_form_cpu_s" in summary:
                paper = totals["paper_form"]
                ours = totals["bilateral"]
                lines.append(f"\nSide by side with the paper's form in this run: {summary['paper_form_cpu_s']:.2f} s CPU, "
                             f"{summary['speedup_cpu_vs_paper_form']:.2f}x ours on CPU time, "
                             f"{summary['speedup_wall_vs_paper_form']:.2f}x on wall time. Slope error against the true "
                             "normals, degrees, averaged over the nine (ours / paper's form; objects where ours is "
                             "at least as accurate): " + "; ".join(
                                 f"{key.replace('_', ' ')} {ours['slope_error_deg_mean_over_objects'][key]:.2f} / "
                                 f"{paper['slope_error_deg_mean_over_objects'][key]:.2f} "
                                 f"({summary['objects_as_accurate_as_paper_form'][key]} of 9)"
                                 for key in ACCURACY_KEYS) + ".")
    ball = result.get("ball_truth", {})
    if "lsq_rmse_rel" in ball:
        lines.append(f"\nBall against its true sphere (RMSE / height range): lsq {ball['lsq_rmse_rel']:.2%}, "
                     f"bilateral {ball['bilateral_rmse_rel']:.2%}, bilateral converged "
                     f"{ball['bilateral_converged_rmse_rel']:.2%}"
                     + (f", paper's form {ball['paper_form_rmse_rel']:.2%}" if "paper_form_rmse_rel" in ball else "")
                     + ".")
    st = result.get("steps")
    if st:
        lines.append("\nSteps scene, per-segment RMSE (px): lsq "
                     + ", ".join(f"{v:.3f}" for v in st["lsq"]["segment_rmse_px"]) + "; bilateral "
                     + ", ".join(f"{v:.3f}" for v in st["bilateral"]["segment_rmse_px"]) + ".")
    sweep = result.get("bilateral_sweep", {})
    if sweep and "skipped" not in sweep:
        lines.append("\nBilateral, speed against accuracy over the nine crops (CPU time; slope error against the true "
                     "normals, mean over the crops, degrees)"
                     + (f", chart `{Path(result['sweep_chart']).name}`" if result.get("sweep_chart") else "") + ":")
        lines.append("\n| setting | CPU s | one-sided mean | one-sided median | central mean | central median |")
        lines.append("|---|---|---|---|---|---|")
        for label, e in sweep.items():
            lines.append(f"| {label} | {e['cpu_s']:.2f} | " + " | ".join(f"{e[k]:.3f}" for k in ACCURACY_KEYS) + " |")
    if result.get("chart"):
        lines.append(f"\nTime against pixel count: `{Path(result['chart']).name}`; log-log slopes from 256^2: "
                     + ", ".join(f"{m} {v:.2f}" for m, v in result["scaling"]["loglog_slope_from_256"].items()
                                 if v is not None) + ".")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="sizes up to 256^2, no DiLiGenT (seconds)")
    parser.add_argument("--output", type=Path, help="JSON file (default: benchmarks/results/integration.json)")
    args = parser.parse_args(argv)
    folder = QUICK_RESULTS if args.quick else RESULTS
    output = args.output or folder / "integration.json"
    results = run(args.quick, progress=lambda s: print(s, file=sys.stderr, flush=True),
                  chart_path=output.with_name("integration_scaling.png"))
    write_json(output, results)
    print(output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
