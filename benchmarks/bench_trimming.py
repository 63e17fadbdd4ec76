"""Rank trimming of the observations on the ten DiLiGenT crops, chosen leave-one-object-out.

    OPENBLAS_NUM_THREADS=1 python -m benchmarks.bench_trimming --output benchmarks/results/external/bench_trimming.json

For each crop, robust Lambertian is fitted on the observations left after
dropping each pixel's darkest and brightest fractions (a grid of both). The
fractions for a crop are chosen on the other nine (the held-out figure, what a
user of an unseen object can expect) and, for comparison, on all ten (the tuned
figure). The rough models are fitted on the default trimmed set too. Times are
the median of three interleaved runs of ``estimate_normals`` on the loaded
stack, relative to the official Lambertian baseline on the same stack.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from benchmarks.common import data_root
from photostereo.estimate import estimate_normals
from photostereo.estimate.observations import DEFAULT_TRIM
from photostereo.evaluate import angular_error
from photostereo.io import load_stack

DARKEST = (0.0, 0.1, 0.2, 0.3)
BRIGHTEST = (0.0, 0.2, 0.3, 0.4, 0.5, 0.6)
ROUGH_MODELS = ("oren-nayar", "fujii")
REPEATS = 3


def mean_error(stack, estimate) -> float:
    return float(np.nanmean(angular_error(estimate.normals, stack.normals_gt, stack.mask)[stack.mask]))


def median_seconds(runs: list) -> float:
    return float(np.median(runs))


def crop_records(stack, grid, rough_models) -> dict:
    """Errors over the grid, the rough models on the default trim, and interleaved timings."""
    errors = {f"{d:g},{b:g}": mean_error(stack, estimate_normals(stack, "lambertian-robust", trim=(d, b)))
              for d, b in grid}
    record = {"robust_lambertian": errors["0,0"], "grid": errors, "rough_trimmed": {}, "seconds": {}}
    timed = {"lambertian": {}, "lambertian-robust": {}, "trimmed": {"trim": DEFAULT_TRIM}}
    runs = {name: [] for name in timed}
    for _ in range(REPEATS):
        for name, options in timed.items():
            model = "lambertian-robust" if name == "trimmed" else name
            start = time.process_time()
            estimate_normals(stack, model, **options)
            runs[name].append(time.process_time() - start)
    record["seconds"] = {name: median_seconds(values) for name, values in runs.items()}
    for model in rough_models:
        start = time.process_time()
        est = estimate_normals(stack, model, trim=DEFAULT_TRIM)
        record["rough_trimmed"][model] = {"error": mean_error(stack, est), "seconds": time.process_time() - start}
        record["rough_trimmed"][model]["untrimmed_error"] = mean_error(stack, estimate_normals(stack, model))
    return record


def choose(records: dict, names: list[str]) -> str:
    """The grid point with the lowest mean error over ``names``."""
    keys = next(iter(records.values()))["grid"].keys()
    return min(keys, key=lambda key: np.mean([records[n]["grid"][key] for n in names]))


def run(quick: bool) -> dict:
    base = data_root()
    root = base / "DiLiGenT" / "pmsData_crop" if base is not None else None
    if root is None or not root.is_dir():
        return {"skipped": f"no DiLiGenT crops under {root or 'PHOTOSTEREO_DATA'}"}
    names = (root / "objects.txt").read_text().split()
    if quick:
        names = names[:2]
    grid = [(d, b) for d in DARKEST for b in BRIGHTEST] if not quick else [(0.0, 0.0), (0.1, 0.5), (0.0, 0.5)]
    records = {}
    for folder in names:
        stack = load_stack(root / folder)
        records[folder.removesuffix("PNG")] = crop_records(stack, grid, ROUGH_MODELS if not quick else ())
    objects = list(records)
    tuned = choose(records, objects)
    for name in objects:
        held_out = choose(records, [n for n in objects if n != name]) if len(objects) > 1 else tuned
        records[name].update(held_out_choice=held_out, held_out=records[name]["grid"][held_out],
                             tuned=records[name]["grid"][tuned])
    return {"objects": records, "tuned_choice": tuned, "default": list(DEFAULT_TRIM),
            "means": {"robust_lambertian": float(np.mean([r["robust_lambertian"] for r in records.values()])),
                      "tuned": float(np.mean([r["tuned"] for r in records.values()])),
                      "held_out": float(np.mean([r["held_out"] for r in records.values()]))}}


def markdown(result: dict) -> str:
    if "skipped" in result:
        return f"Skipped: {result['skipped']}.\n"
    lines = [
        "Robust Lambertian on each pixel's observations less its darkest and brightest fractions "
        f"(grid {', '.join(map(str, DARKEST))} x {', '.join(map(str, BRIGHTEST))}). *Held out*: the "
        "fractions chosen on the other nine crops; *tuned*: chosen on all ten "
        f"({result['tuned_choice']}). Mean angular error in degrees; CPU seconds are medians of "
        f"{REPEATS} interleaved runs, relative to the official Lambertian baseline on the same stack.",
        "",
        "| object | robust Lambertian | trimmed, held out (choice) | trimmed, tuned | Oren–Nayar trimmed (untrimmed) "
        "| Fujii trimmed (untrimmed) | trimmed / Lambertian CPU |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in result["objects"].items():
        rough = [f"{r['rough_trimmed'][m]['error']:.2f} ({r['rough_trimmed'][m]['untrimmed_error']:.2f})"
                 if m in r["rough_trimmed"] else "—" for m in ROUGH_MODELS]
        ratio = r["seconds"]["trimmed"] / max(r["seconds"]["lambertian"], 1e-9)
        lines.append(f"| {name} | {r['robust_lambertian']:.2f} | {r['held_out']:.2f} ({r['held_out_choice']}) | "
                     f"{r['tuned']:.2f} | {rough[0]} | {rough[1]} | {ratio:.1f}x |")
    m = result["means"]
    lines.append(f"| **mean** | **{m['robust_lambertian']:.2f}** | **{m['held_out']:.2f}** | **{m['tuned']:.2f}** "
                 "| | | |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="two crops, three grid points")
    parser.add_argument("--output", type=Path, required=True)
    args = parser.parse_args(argv)
    result = run(args.quick)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(result, indent=2) + "\n")
    print(markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
