"""Light calibration on real data (UW psmImages): chrome sphere against lights.txt, and gray.

Prints JSON: the chrome sphere's circle, each calibrated light's angle from
UW's ``lights.txt`` (a reference made with another sphere circle, not the
truth), and the Lambertian least-squares error on the matte ``gray`` sphere
against its analytic normals (mask circle, inner 80% of the radius) with each
light set. The calibrations are written with the ``calibrate`` command and
read back as ``reconstruct --lights OUTDIR`` reads them. The camera's focal
length is unknown, so the perspective option is shown for a few assumed ones
(the gray normals stay orthographic, so those rows are indicative only).

Usage: ``python benchmarks/bench_calibration.py [--output FILE]``
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def data_root() -> Path:
    return Path(os.environ.get("PHOTOSTEREO_DATA", REPO.parent / "shared" / "data"))


def angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0)))


def sphere_errors(stack, truth: np.ndarray, inner: np.ndarray) -> dict:
    """Mean and median angular error of plain and robust Lambertian least squares."""
    from photostereo.estimate.lambertian import fit_lambertian, fit_lambertian_robust

    grey = stack.grey()[:, inner]
    out = {}
    for name, fit in (("lambertian", fit_lambertian(grey, stack.light_directions)),
                      ("lambertian_robust", fit_lambertian_robust(
                          grey, stack.light_directions, stack.valid_observations()[:, inner]))):
        err = angles_deg(np.nan_to_num(fit.normals), truth[inner])
        out[name] = {"mean_deg": round(float(err.mean()), 3), "median_deg": round(float(np.median(err)), 3)}
    return out


def matte_held_out(chrome_lit, sphere, matte_normals: np.ndarray, truth: np.ndarray, inner: np.ndarray) -> dict:
    """Gray's intensities fitted on one half of the sphere, its Lambertian error on the other half.

    UW has one matte sphere, so ``chrome + matte intensities`` fits and scores the same
    pixels; a half held out says how much of that row's gain carries to pixels the fit
    did not see. ``chrome_lit`` is gray with the chrome directions.
    """
    from photostereo.calibration import fit_matte

    rows, cols = np.mgrid[0:truth.shape[0], 0:truth.shape[1]]
    halves = {"left": cols < sphere.centre[1], "right": cols >= sphere.centre[1],
              "top": rows < sphere.centre[0], "bottom": rows >= sphere.centre[0]}
    out = {}
    for fitted, scored in (("left", "right"), ("right", "left"), ("top", "bottom"), ("bottom", "top")):
        normals = np.where(halves[fitted][..., None], matte_normals, np.nan)
        fit = fit_matte(chrome_lit.images, chrome_lit.valid_observations(), normals, chrome_lit.light_directions)
        lit = chrome_lit.with_lights(chrome_lit.light_directions, chrome_lit.light_intensities * fit.intensities)
        part = inner & halves[scored]
        out[f"fitted on {fitted}, scored on {scored}"] = {
            "chrome": sphere_errors(chrome_lit, truth, part)["lambertian"],
            "chrome + held-out matte intensities": sphere_errors(lit, truth, part)["lambertian"],
        }
    return out


PERSPECTIVE_FOCALS_PX = (800, 1000, 1500, 2500)
"""Focal lengths tried for UW (512 x 340 images): about 35 to 12 degrees across."""


def calibrate_to(folder: Path, uw: Path, matte: bool, refine: bool = False, focal: float | None = None) -> Path:
    from photostereo.cli.main import main

    args = ["calibrate", "--chrome", str(uw / "chrome.txt"), "-o", str(folder), "--quiet"]
    if focal is not None:
        args += ["--focal-length", str(focal)]
    if matte:
        args += ["--matte", str(uw / "gray.txt")]
    if refine:
        args += ["--refine-directions"]
    if main(args) != 0:
        raise SystemExit(f"calibrate failed: {' '.join(args)}")
    return folder


def run() -> dict:
    from photostereo.calibration import fit_matte, sphere_from_mask, sphere_normals
    from photostereo.io import load_stack, read_light_directions

    uw = data_root() / "UW_psmImages" / "psmImages"
    if not (uw / "chrome.txt").exists():
        return {"skipped": f"UW psmImages not found under {uw} (set PHOTOSTEREO_DATA)"}
    reference = read_light_directions(uw / "lights.txt")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        start = time.perf_counter()
        chrome_only = calibrate_to(tmp / "chrome", uw, matte=False)
        seconds = time.perf_counter() - start
        with_matte = calibrate_to(tmp / "matte", uw, matte=True)
        refined = calibrate_to(tmp / "refined", uw, matte=True, refine=True)
        report = json.loads((with_matte / "calibration.json").read_text())
        directions = read_light_directions(chrome_only / "light_directions.txt")
        diff = angles_deg(directions, reference)

        gray = load_stack(uw / "gray.txt")
        sphere = sphere_from_mask(gray.mask)
        truth = sphere_normals(sphere, gray.shape, 0.8)
        inner = np.isfinite(truth[..., 0]) & gray.mask
        # lights.txt with intensities fitted on gray for its own directions, for a fair comparison.
        matte_normals = sphere_normals(sphere, gray.shape, 0.9)
        matte_normals[~gray.mask] = np.nan
        ref_fit = fit_matte(gray.images, gray.valid_observations(), matte_normals, reference)
        sets = {
            "lights.txt": gray,
            "lights.txt + matte intensities": gray.with_lights(reference, ref_fit.intensities),
            "chrome": load_stack(uw / "gray.txt", lights=chrome_only),
            "chrome + matte intensities": load_stack(uw / "gray.txt", lights=with_matte),
            "chrome + matte, directions refined on gray (circular)": load_stack(uw / "gray.txt", lights=refined),
        }
        gray_errors = {name: sphere_errors(stack, truth, inner) for name, stack in sets.items()}
        held_out = matte_held_out(sets["chrome"], sphere, matte_normals, truth, inner)
        # The UW camera's focal length is not known: a sweep shows what perspective changes.
        perspective = {}
        for focal in PERSPECTIVE_FOCALS_PX:
            chrome_p = calibrate_to(tmp / f"chrome_f{focal}", uw, matte=False, focal=focal)
            matte_p = calibrate_to(tmp / f"matte_f{focal}", uw, matte=True, focal=focal)
            dirs = read_light_directions(chrome_p / "light_directions.txt")
            perspective[str(focal)] = {
                "mean_angle_from_lights_txt_deg": round(float(angles_deg(dirs, reference).mean()), 3),
                "chrome": sphere_errors(load_stack(uw / "gray.txt", lights=chrome_p), truth, inner)["lambertian"],
                "chrome + matte intensities": sphere_errors(
                    load_stack(uw / "gray.txt", lights=matte_p), truth, inner)["lambertian"],
            }
    return {
        "dataset": "UW psmImages (Steven Seitz, University of Washington), 12 lights, 8-bit",
        "chrome": {
            "sphere": report["chrome"]["sphere"],
            "seconds": round(seconds, 3),
            "angle_from_lights_txt_deg": [round(float(v), 3) for v in diff],
            "mean_angle_from_lights_txt_deg": round(float(diff.mean()), 3),
            "median_angle_from_lights_txt_deg": round(float(np.median(diff)), 3),
            "max_angle_from_lights_txt_deg": round(float(diff.max()), 3),
            "highlight_area_px": [light["blob_area"] for light in report["lights"]],
        },
        "matte": {
            "sphere": report["matte"]["sphere"],
            "intensities_grey": [round(float(np.mean(light["intensity"])), 4) for light in report["lights"]],
            "fit_residual": [round(light["matte_residual"], 4) for light in report["lights"]],
        },
        "gray_sphere_normals_inner_80pct": gray_errors,
        "matte_intensities_held_out_halves": held_out,
        "perspective_assumed_focal_px": perspective,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", metavar="FILE", help="also write the JSON here")
    args = parser.parse_args(argv)
    result = run()
    text = json.dumps(result, indent=2)
    print(text)
    if args.output:
        Path(args.output).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    sys.exit(main())
