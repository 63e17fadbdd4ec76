"""True-depth accuracy of the integrators on DiLiGenT, beside Cao et al.'s published MADE, and their CPU time.

For each of the nine objects under ``$PHOTOSTEREO_DATA/DiLiGenT/depth_gt`` (the
ground-truth normals, mask, camera matrix and true depth bundled with Cao et al.'s
"Bilateral Normal Integration", ECCV 2022; see SOURCE.md there), from the true
normals:

* perspective ``lsq`` (:func:`photostereo.integrate.integrate_perspective`) and
  perspective ``bilateral`` (:func:`photostereo.integrate.integrate_perspective_bilateral`),
  scored by the paper's MADE: scale the depth ``z`` by ``s = median(depth_gt / z)``
  over the mask, then ``mean |s z - depth_gt|`` in mm;
* orthographic ``lsq`` and ``bilateral`` (:func:`photostereo.integrate.integrate`),
  scored by the affine-fitted MAE: the least-squares scale and offset ``a h + b``
  of the height ``h`` (pixels, toward the camera) against ``depth_gt``, then
  ``mean |a h + b - depth_gt|`` in mm.

CPU time (``time.process_time``) of each call, median of ``--repeats`` runs
interleaved over objects and methods (each method warmed up first, so that no
run pays for compiling). Run it with ``OPENBLAS_NUM_THREADS=1`` (the JSON records
the setting); ``benchmarks.external`` does. Beside ours, the MADE that Cao et
al.'s code gets on the same maps (SOURCE.md: its published values, k = 2), and
the totals the issue's goals are stated in: objects where perspective bilateral
is at least as accurate as Cao et al., its mean MADE, and its CPU time over the
nine against perspective ``lsq``'s in the same run.

Usage: ``OPENBLAS_NUM_THREADS=1 python -m benchmarks.bench_depth [--quick] [--objects A B ...]
[--repeats N] [--output FILE]``. Without the data it says so, writes a JSON that
says so, and exits 0.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.common import QUICK_RESULTS, RESULTS, data_root, machine_info, write_json
from photostereo.integrate import integrate

OBJECTS = ("bear", "buddha", "cat", "cow", "goblet", "harvest", "pot1", "pot2", "reading")
QUICK_OBJECTS = ("cat", "pot1", "reading")
BINI_MADE_MM = {"bear": 0.334, "buddha": 1.098, "cat": 0.074, "cow": 0.058, "goblet": 9.018, "harvest": 1.838,
                "pot1": 0.635, "pot2": 0.220, "reading": 0.257}
"""Cao et al.'s perspective bilateral integration (their code, k = 2), MADE in mm: the
published values, reproduced with their code on these maps (SOURCE.md)."""
BINI_SOURCE = ("Cao et al., Bilateral Normal Integration, ECCV 2022, perspective, k = 2; "
               "published MADE, reproduced with their code at commit 93ad6d5 (depth_gt/SOURCE.md)")
METHODS = {
    "perspective_lsq": ("lsq", True),
    "perspective_bilateral": ("bilateral", True),
    "orthographic_lsq": ("lsq", False),
    "orthographic_bilateral": ("bilateral", False),
}
"""Column name: (integrate()'s method, with the camera matrix)."""


def made(depth: np.ndarray, depth_gt: np.ndarray, mask: np.ndarray) -> float:
    """Cao et al.'s MADE: ``s = median(depth_gt / z)``, then ``mean |s z - depth_gt|``, over the mask."""
    z, truth = depth[mask].astype(np.float64), depth_gt[mask].astype(np.float64)
    return float(np.mean(np.abs(np.median(truth / z) * z - truth)))


def affine_mae(height: np.ndarray, depth_gt: np.ndarray, mask: np.ndarray) -> float:
    """``mean |a h + b - depth_gt|`` over the mask, ``a``, ``b`` the least-squares fit of ``h`` to ``depth_gt``."""
    h, truth = height[mask].astype(np.float64), depth_gt[mask].astype(np.float64)
    design = np.stack([h, np.ones_like(h)], axis=1)
    coefficients = np.linalg.lstsq(design, truth, rcond=None)[0]
    return float(np.mean(np.abs(design @ coefficients - truth)))


def load(folder: Path, name: str):
    """normals (H, W, 3) float64, mask (H, W) bool, K (3, 3), depth_gt (H, W) float64 of one object."""
    with np.load(folder / f"{name}.npz") as data:
        return (data["normals"].astype(np.float64), data["mask"].astype(bool), data["K"].astype(np.float64),
                data["depth_gt"].astype(np.float64))


def _call(column: str, normals, mask, K):
    method, perspective = METHODS[column]
    return integrate(normals, mask, method, K=K if perspective else None)


def _warm_up(normals, mask, K) -> None:
    """Run each method once on a small window of an object, so that timed runs compile nothing."""
    rows, cols = np.nonzero(mask)
    r, c = int(np.median(rows)), int(np.median(cols))
    window = np.zeros_like(mask)
    window[r - 16:r + 16, c - 16:c + 16] = True
    for column in METHODS:
        _call(column, normals, mask & window, K)


def run(folder: Path, objects, repeats: int, progress=print) -> dict:
    data = {name: load(folder, name) for name in objects}
    _warm_up(*data[objects[0]][:3])
    cpu = {name: {column: [] for column in METHODS} for name in objects}
    rows = {name: {"object": name, "pixels": int(data[name][1].sum()), "bini_made_mm": BINI_MADE_MM.get(name)}
            for name in objects}
    for repeat in range(repeats):
        for name in objects:
            normals, mask, K, depth_gt = data[name]
            for column in METHODS:
                start = time.process_time()
                surface, result = _call(column, normals, mask, K)
                cpu[name][column].append(time.process_time() - start)
                if repeat == 0:
                    # Pixels whose normal faces away are left out by every integrator (NaN
                    # there); the error is over the mask pixels that have a surface.
                    scored = mask & np.isfinite(surface)
                    error = (made(surface, depth_gt, scored) if METHODS[column][1]
                             else affine_mae(surface, depth_gt, scored))
                    rows[name][column] = {"error_mm": error, "iterations": result.iterations,
                                          "converged": result.converged,
                                          "left_out_facing_away": int(result.facing_away)}
            progress(f"{name} (repeat {repeat + 1}/{repeats}): " + ", ".join(
                f"{column} {rows[name][column]['error_mm']:.3f} mm {cpu[name][column][-1]:.2f} s" for column in METHODS))
    for name in objects:
        for column in METHODS:
            rows[name][column]["cpu_s"] = statistics.median(cpu[name][column])
    table = [rows[name] for name in objects]
    return {"objects": table, "summary": summarise(table)}


def summarise(table: list) -> dict:
    """Totals over the objects: mean errors, CPU sums, and the issue's goals for perspective bilateral."""
    out = {column: {"mean_error_mm": float(np.mean([row[column]["error_mm"] for row in table])),
                    "cpu_s": float(sum(row[column]["cpu_s"] for row in table))} for column in METHODS}
    compared = [row for row in table if row["bini_made_mm"] is not None]
    out["bini_mean_made_mm"] = float(np.mean([row["bini_made_mm"] for row in compared])) if compared else None
    out["perspective_bilateral_as_accurate_as_bini"] = sum(
        row["perspective_bilateral"]["error_mm"] <= row["bini_made_mm"] for row in compared)
    out["objects_compared_with_bini"] = len(compared)
    out["perspective_bilateral_cpu_over_lsq"] = (out["perspective_bilateral"]["cpu_s"]
                                                 / max(out["perspective_lsq"]["cpu_s"], 1e-12))
    return out


def _left_out_words(result: dict) -> str:
    counts = [f"{row['object']} {row['orthographic_lsq'].get('left_out_facing_away', 0)}"
              for row in result["objects"] if row["orthographic_lsq"].get("left_out_facing_away")]
    return ", ".join(counts) or "none here"


def markdown(result: dict) -> str:
    """The report's section for this script's JSON: one row per object, then the totals."""
    if result.get("skipped"):
        return f"Skipped: {result['skipped']}\n"
    lines = [f"BLAS threads: {result['machine'].get('blas_threads')}; CPU seconds are medians of "
             f"{result['repeats']} interleaved runs. Perspective: MADE (Cao et al.'s metric, median scale) in mm; "
             "orthographic: MAE after a least-squares scale and offset, in mm. Each over the mask pixels that "
             "have a surface: the orthographic integrators leave out the true normals with n_z <= 0 "
             "(" + _left_out_words(result) + ").", "",
             "| object | pixels | persp. lsq mm (s) | persp. bilateral mm (s) | Cao et al. MADE mm "
             "| ortho. lsq mm (s) | ortho. bilateral mm (s) |",
             "|---|---|---|---|---|---|---|"]

    def cell(entry):
        return f"{entry['error_mm']:.3f} ({entry['cpu_s']:.2f})"

    for row in result["objects"]:
        bini = row["bini_made_mm"]
        lines.append(f"| {row['object']} | {row['pixels']} | {cell(row['perspective_lsq'])} | "
                     f"{cell(row['perspective_bilateral'])} | {'–' if bini is None else f'{bini:.3f}'} | "
                     f"{cell(row['orthographic_lsq'])} | {cell(row['orthographic_bilateral'])} |")
    s = result["summary"]
    lines.append(f"| **mean mm (total s)** | | {s['perspective_lsq']['mean_error_mm']:.3f} "
                 f"({s['perspective_lsq']['cpu_s']:.2f}) | {s['perspective_bilateral']['mean_error_mm']:.3f} "
                 f"({s['perspective_bilateral']['cpu_s']:.2f}) | "
                 + ("–" if s["bini_mean_made_mm"] is None else f"{s['bini_mean_made_mm']:.3f}")
                 + f" | {s['orthographic_lsq']['mean_error_mm']:.3f} ({s['orthographic_lsq']['cpu_s']:.2f}) | "
                 f"{s['orthographic_bilateral']['mean_error_mm']:.3f} ({s['orthographic_bilateral']['cpu_s']:.2f}) |")
    lines.append(f"\nPerspective bilateral at least as accurate as Cao et al. on "
                 f"{s['perspective_bilateral_as_accurate_as_bini']} of {s['objects_compared_with_bini']} objects; "
                 f"its CPU time {s['perspective_bilateral_cpu_over_lsq']:.2f}x perspective lsq's in this run.")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help=f"{', '.join(QUICK_OBJECTS)} only, one run each")
    parser.add_argument("--objects", nargs="+", choices=OBJECTS, help="these objects only (default: all nine)")
    parser.add_argument("--repeats", type=int, default=None, help="timed runs per method and object (default 3)")
    parser.add_argument("--output", type=Path, help="JSON file (default: benchmarks/results/depth.json)")
    args = parser.parse_args(argv)
    output = args.output or (QUICK_RESULTS if args.quick else RESULTS) / "depth.json"
    objects = tuple(args.objects or (QUICK_OBJECTS if args.quick else OBJECTS))
    repeats = args.repeats or (1 if args.quick else 3)
    if repeats < 1:
        parser.error(f"--repeats: must be at least 1, got {repeats}")
    root = data_root()
    folder = None if root is None else root / "DiLiGenT" / "depth_gt"
    missing = [name for name in objects if folder is None or not (folder / f"{name}.npz").is_file()]
    if missing:
        reason = (f"no true depth for {', '.join(missing)} under "
                  f"{folder if folder is not None else '$PHOTOSTEREO_DATA (not found)'}")
        print(f"bench_depth: skipped: {reason}", file=sys.stderr)
        write_json(output, {"skipped": reason, "machine": machine_info()})
        return 0
    result = run(folder, objects, repeats, progress=lambda s: print(s, file=sys.stderr, flush=True))
    result.update(machine=machine_info(), repeats=repeats, bini_source=BINI_SOURCE)
    write_json(output, result)
    print(markdown(result))
    print(output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
