"""Light calibration on real data (UW psmImages): chrome sphere against lights.txt, and gray.

Prints JSON: the chrome sphere's circle, each calibrated light's angle from
UW's ``lights.txt`` (a reference made with another sphere circle, not the
truth), and the error on the matte ``gray`` sphere against its analytic
normals (mask circle, inner 80% of the radius) with each light set, for
Lambertian least squares, robust Lambertian, the default model (the whole
``reconstruct`` estimate) and Oren-Nayar. The calibrations are written with
the ``calibrate`` command and read back as ``reconstruct --lights OUTDIR``
reads them. The camera's focal length is unknown: ``calibrate --focal-length
auto`` fits it on the matte sphere, scored here (where kept) against the
sphere's perspective normals at that focal length as well, and with the focal
length fitted on one half of gray and scored on the other; a few assumed ones
are shown too (the gray normals stay orthographic there, so those rows are
indicative only).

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


def _stats(normals: np.ndarray, truth: np.ndarray) -> dict:
    err = angles_deg(np.nan_to_num(normals), truth)
    return {"mean_deg": round(float(err.mean()), 3), "median_deg": round(float(np.median(err)), 3)}


def sphere_errors(stack, truth: np.ndarray, inner: np.ndarray) -> dict:
    """Mean and median angular error of plain and robust Lambertian least squares."""
    from photostereo.estimate.lambertian import fit_lambertian, fit_lambertian_robust

    grey = stack.grey()[:, inner]
    return {"lambertian": _stats(fit_lambertian(grey, stack.light_directions).normals, truth[inner]),
            "lambertian_robust": _stats(fit_lambertian_robust(grey, stack.light_directions,
                                                              stack.valid_observations()[:, inner]).normals,
                                        truth[inner])}


def model_normals(stack) -> dict:
    """(H, W, 3) normals of the default model (``reconstruct``'s whole estimate) and of Oren-Nayar."""
    from photostereo.estimate import estimate_normals
    from photostereo.pipeline import reconstruct

    return {"default": reconstruct(stack, make_mesh=False).estimate.normals,
            "oren_nayar": estimate_normals(stack, "oren-nayar").normals}


def all_errors(stack, truths: dict, inner_of) -> dict:
    """``sphere_errors`` and the default and Oren-Nayar errors against each truth in ``truths``."""
    models = model_normals(stack)
    out = {}
    for name, truth in truths.items():
        inner = inner_of(truth)
        scores = sphere_errors(stack, truth, inner)
        scores.update({model: _stats(normals[inner], truth[inner]) for model, normals in models.items()})
        out[name] = scores
    return out


HALVES = (("left", "right"), ("right", "left"), ("top", "bottom"), ("bottom", "top"))
"""The held-out halves of gray: (fitted on, scored on)."""


def sphere_halves(sphere, shape) -> dict:
    """(H, W) bool masks of the image's halves about the sphere's centre, by name."""
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]]
    return {"left": cols < sphere.centre[1], "right": cols >= sphere.centre[1],
            "top": rows < sphere.centre[0], "bottom": rows >= sphere.centre[0]}


def matte_held_out(chrome_lit, sphere, matte_normals: np.ndarray, truth: np.ndarray, inner: np.ndarray) -> dict:
    """Gray's intensities fitted on one half of the sphere, its Lambertian error on the other half.

    UW has one matte sphere, so ``chrome + matte intensities`` fits and scores the same
    pixels; a half held out says how much of that row's gain carries to pixels the fit
    did not see. ``chrome_lit`` is gray with the chrome directions.
    """
    from photostereo.calibration import fit_matte

    halves = sphere_halves(sphere, truth.shape[:2])
    out = {}
    for fitted, scored in HALVES:
        normals = np.where(halves[fitted][..., None], matte_normals, np.nan)
        fit = fit_matte(chrome_lit.images, chrome_lit.valid_observations(), normals, chrome_lit.light_directions)
        lit = chrome_lit.with_lights(chrome_lit.light_directions, chrome_lit.light_intensities * fit.intensities)
        part = inner & halves[scored]
        out[f"fitted on {fitted}, scored on {scored}"] = {
            "chrome": sphere_errors(chrome_lit, truth, part)["lambertian"],
            "chrome + held-out matte intensities": sphere_errors(lit, truth, part)["lambertian"],
        }
    return out


def focal_held_out(uw: Path, sphere) -> dict:
    """The focal length fitted on one half of gray, the Lambertian error on the other half.

    The other half's observations are marked unusable, so the sphere's circle is still
    found on the whole mask. The directions are the chrome sphere's at that focal
    length (no matte intensities), scored against gray's perspective normals there,
    beside the orthographic chrome directions against its orthographic normals.
    """
    from photostereo.calibration import calibrate, centred_camera, fit_focal_length, sphere_normals
    from photostereo.calibration.files import read_sphere_images
    from photostereo.io import load_stack

    chrome = read_sphere_images(uw / "chrome.txt")
    matte = read_sphere_images(uw / "gray.txt")
    shape = matte.images.shape[1:3]
    halves = sphere_halves(sphere, shape)
    gray = load_stack(uw / "gray.txt")

    def error(camera, part):
        directions = calibrate(chrome.images, chrome.saturated, chrome.mask, camera=camera).directions
        truth = sphere_normals(sphere, shape, 0.8, camera)
        scored = np.isfinite(truth[..., 0]) & matte.mask & part
        return sphere_errors(gray.with_lights(directions), truth, scored)["lambertian"]

    out = {}
    for fitted, scored in HALVES:
        fit = fit_focal_length(chrome.images, chrome.saturated, chrome.mask, matte.images,
                               matte.saturated | ~halves[fitted][None], matte.mask)
        camera = None if fit.focal_px is None else centred_camera(fit.focal_px, shape)
        out[f"fitted on {fitted}, scored on {scored}"] = {
            "focal_px": None if fit.focal_px is None else round(fit.focal_px, 1),
            "orthographic": error(None, halves[scored]),
            "fitted focal": error(camera, halves[scored]),
        }
    return out


PERSPECTIVE_FOCALS_PX = (800, 1000, 1500, 2500)
"""Focal lengths tried for UW (512 x 340 images): about 35 to 12 degrees across."""


def calibrate_to(folder: Path, uw: Path, matte: bool, refine: bool = False, focal="orthographic") -> Path:
    """``calibrate`` into ``folder``; ``focal``: a number of pixels, ``"orthographic"`` or ``"auto"``."""
    from photostereo.cli.main import main

    args = ["calibrate", "--chrome", str(uw / "chrome.txt"), "-o", str(folder), "--quiet",
            "--focal-length", str(focal)]
    if matte:
        args += ["--matte", str(uw / "gray.txt")]
    if refine:
        args += ["--refine-directions"]
    if main(args) != 0:
        raise SystemExit(f"calibrate failed: {' '.join(args)}")
    return folder


def run() -> dict:
    from photostereo.calibration import centred_camera, fit_matte, sphere_from_mask, sphere_normals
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
            "chrome (orthographic)": load_stack(uw / "gray.txt", lights=chrome_only),
            "chrome + matte intensities (orthographic)": load_stack(uw / "gray.txt", lights=with_matte),
            "chrome + matte, directions refined on gray (orthographic; circular)": load_stack(
                uw / "gray.txt", lights=refined),
        }
        fitted = calibrate_to(tmp / "fitted", uw, matte=True, focal="auto")
        focal_fit = json.loads((fitted / "calibration.json").read_text())["focal_length_fit"]
        directions_only = tmp / "fitted_directions"
        directions_only.mkdir()
        (directions_only / "light_directions.txt").write_bytes((fitted / "light_directions.txt").read_bytes())
        sets["chrome, focal length fitted on gray"] = load_stack(uw / "gray.txt", lights=directions_only)
        sets["chrome + matte intensities, focal length fitted on gray"] = load_stack(
            uw / "gray.txt", lights=fitted)
        perspective_truth = None
        if focal_fit["focal_px"] is not None:
            perspective_truth = sphere_normals(sphere, gray.shape, 0.8,
                                               centred_camera(focal_fit["focal_px"], gray.shape))

        def inner_of(t):
            return np.isfinite(t[..., 0]) & gray.mask

        gray_errors, gray_errors_perspective = {}, {}
        for name, stack in sets.items():
            truths = {"orthographic": truth}
            if "focal length fitted" in name and perspective_truth is not None:
                truths["perspective"] = perspective_truth
            scores = all_errors(stack, truths, inner_of)
            gray_errors[name] = scores["orthographic"]
            if "perspective" in scores:
                gray_errors_perspective[name] = scores["perspective"]
        held_out = matte_held_out(sets["chrome (orthographic)"], sphere, matte_normals, truth, inner)
        focal_halves = focal_held_out(uw, sphere)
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
        "focal_length_fit": focal_fit,
        "gray_against_perspective_normals_at_fitted_focal": gray_errors_perspective,
        "focal_length_held_out_halves": focal_halves,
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
