"""Per-light intensity refinement from the object (``reconstruct --refine-intensities``) on real data.

Mean angular error with and without the refinement: UW gray (against the
analytic sphere of ``benchmarks.realdata.gray_truth``) under UW's ``lights.txt``
and under our own ``calibrate`` of the chrome sphere, for every diffuse model and
auto; the ten DiLiGenT crops and the 16-bit ball for robust Lambertian and auto.
The refinement runs as the pipeline runs it (:func:`photostereo.pipeline.refined_stack`).
Prints one JSON object per stack and model. Not one of the ``bench_*.py`` scripts
the report runs: it measures an option that auto does not use.

Usage: ``python -m benchmarks.intensity_refinement [--only gray|diligent] [--models M,M]``
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

GRAY_MODELS = ("lambertian", "lambertian-robust", "oren-nayar", "fujii", "auto")
DILIGENT_MODELS = ("lambertian-robust", "auto")


def mean_error(est, truth: np.ndarray, where: np.ndarray) -> float:
    """Mean angular error in degrees over ``where``, invalid pixels counted as 90."""
    from photostereo.evaluate import angular_error

    error = angular_error(est.normals, truth, where)[where]
    return float(np.where(np.isfinite(error), error, 90.0).mean())


def compare(name: str, stack, truth, where, models) -> None:
    """Print, per model, the error without and with the refinement and the refinement's record."""
    from photostereo.estimate import estimate_normals
    from photostereo.pipeline import refined_stack

    refinements = {}
    for model in models:
        # One refinement per pixel model: auto and the Lambertian models share robust Lambertian's.
        key = model if model in ("oren-nayar", "fujii") else "lambertian-robust"
        if key not in refinements:
            start = time.process_time()
            refinements[key] = (*refined_stack(stack, key), time.process_time() - start)
        refined, record, seconds = refinements[key]
        plain, better = estimate_normals(stack, model), estimate_normals(refined, model)
        print(json.dumps({"stack": name, "model": model, "without_deg": round(mean_error(plain, truth, where), 3),
                          "with_deg": round(mean_error(better, truth, where), 3),
                          "chose": [plain.info["model"], better.info["model"]], "applied": record["applied"],
                          "scales_range": [round(min(record["scales"]), 4), round(max(record["scales"]), 4)],
                          "fitted_combinations": record["fitted_combinations"],
                          "weakest_shares": record["information_shares"][:3], "refine_cpu_s": round(seconds, 2)}),
              flush=True)


def gray(models) -> None:
    from benchmarks.common import data_root
    from benchmarks.realdata import gray_truth
    from photostereo.cli.main import main
    from photostereo.io import load_stack

    uw = data_root() / "UW_psmImages" / "psmImages"
    with tempfile.TemporaryDirectory() as tmp:
        own = Path(tmp) / "chrome"
        main(["calibrate", "--chrome", str(uw / "chrome.txt"), "-o", str(own), "--quiet"])
        for label, lights in (("UW gray, lights.txt", None), ("UW gray, own calibrate", own)):
            stack = load_stack(uw / "gray.txt", lights=lights)
            truth, where, _ = gray_truth(stack.mask)
            compare(label, stack, truth, where, models)


def diligent(models) -> None:
    from benchmarks.common import data_root
    from benchmarks.realdata import FULL, real_stacks
    from photostereo.io import load_stack

    for item in real_stacks(data_root(), {**FULL, "uw": []}):
        stack = load_stack(item.path)
        compare(item.name, stack, stack.normals_gt, stack.mask, models)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=("gray", "diligent"))
    parser.add_argument("--models", help="comma-separated, instead of each part's own list")
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore")
    chosen = args.models.split(",") if args.models else None
    if args.only in (None, "gray"):
        gray(chosen or GRAY_MODELS)
    if args.only in (None, "diligent"):
        diligent(chosen or DILIGENT_MODELS)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
