"""Diffuse + specular lobes on the DiLiGenT crops, hyper-parameters chosen leave-one-object-out.

    python -m benchmarks.bench_specular --output benchmarks/results/external/bench_specular.json

For each of the ten DiLiGenT crops the lobe fit (:mod:`photostereo.estimate.specular`,
``lambertian+specular``) runs at each Cauchy scale and lobe dictionary of a small
grid, and its fallback rule (normal turned more than T deg from robust Lambertian
and RMS residual not below t times robust Lambertian's) is applied at each (T, t)
of a grid. The setting for a crop is chosen on the other nine (the held-out
figure, what a user of an unseen object can expect) and, for comparison, on all
ten (the tuned figure). ``estimate_normals(stack, "lambertian+specular")`` with the
shipped defaults is then run on every crop, the 16-bit ball and UW gray, its CPU
time (``time.process_time``, all threads of this process) against the official
Lambertian baseline's and robust Lambertian's on the same stack.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from benchmarks.bench_trimming import choose
from benchmarks.common import Deadline, data_root
from photostereo.estimate import distrust_unseen_and_unlit, estimate_normals, masked_observations
from photostereo.estimate.lambertian import fit_lambertian_robust, observation_noise
from photostereo.estimate.specular import (
    CAUCHY_SCALE,
    LOBE_ALPHAS,
    MAX_TURN_DEG,
    MIN_RESIDUAL_GAIN,
    fit_diffuse_specular,
    unsupported_pixels,
)
from photostereo.evaluate import angular_error
from photostereo.io import load_stack

SETTINGS = ((CAUCHY_SCALE, LOBE_ALPHAS), (1.5, LOBE_ALPHAS), (CAUCHY_SCALE, (0.1, 0.3)))
"""(Cauchy scale, lobe widths) fitted: the defaults, then one change at a time (few: each
is a fit of every crop, and the whole script must finish within the external runner's
limit on a shared 2-core machine)."""
TURNS = (10.0, 20.0, 30.0, 180.0)
GAINS = (0.6, 0.7, 0.8, 0.9)
"""The fallback rule's grid: (T, t); T = 180 never falls back."""
QUICK_CROPS = ("ball", "pot1")
BUDGET_S = 840.0
"""Wall time after which no new stack starts (the external runner stops a script at 900 s)."""


def _key(setting, turn, gain) -> str:
    scale, alphas = setting
    return f"scale {scale:g}, alphas {','.join(f'{a:g}' for a in alphas)}, T {turn:g}, t {gain:g}"


def _mean_error(normals, truth, mask) -> float:
    return float(np.nanmean(angular_error(normals, truth, mask)[mask]))


def grid_errors(stack, settings=SETTINGS) -> dict:
    """Mean angular error of each (setting, T, t) on one stack, from one lobe fit per setting."""
    intensities, usable = masked_observations(stack)
    lights = stack.light_directions
    noise = observation_noise(intensities, lights, usable, stack.mask)
    usable = noise.usable(intensities, stack.saturated[:, stack.mask])
    start = fit_lambertian_robust(intensities, lights, usable)
    brightest = float(np.max(stack.light_intensities))  # the unlit rules' units, as estimate_normals takes them
    errors = {}
    for setting in settings:
        scale, alphas = setting
        raw = fit_diffuse_specular(intensities, usable, lights, start, "lambertian+specular", noise=noise,
                                   alphas=alphas, scale=scale, max_turn_deg=180.0, brightest_intensity=brightest)
        for turn in TURNS:
            for gain in GAINS if turn < 180.0 else GAINS[:1]:
                back = unsupported_pixels(raw, start, turn, gain, brightest)
                normals = np.where(back[:, None], start.normals, raw.normals)
                fit = type(raw)(normals=normals, albedo=np.where(back, start.albedo, raw.albedo),
                                valid=raw.valid.copy(), residual=raw.residual)
                distrust_unseen_and_unlit(fit, np.zeros((len(normals), 1)), "lambertian+specular", brightest)
                full = np.full(stack.shape + (3,), np.nan)
                full[stack.mask] = np.where(fit.valid[:, None], fit.normals, np.nan)
                errors[_key(setting, turn, gain)] = _mean_error(full, stack.normals_gt, stack.mask)
    return errors


def timed_runs(stack, truth, eval_mask) -> dict:
    """The shipped ``lambertian+specular`` against the Lambertian baselines: error, CPU s, specular map."""
    out = {}
    for model in ("lambertian", "lambertian-robust", "lambertian+specular"):
        start = time.process_time()
        est = estimate_normals(stack, model)
        seconds = time.process_time() - start
        out[model] = {"error": _mean_error(est.normals, truth, eval_mask), "cpu_s": seconds}
        if est.specular is not None:
            lobes = est.specular[stack.mask]
            out[model]["specular"] = {**est.info["specular"],
                                      "lobe_weight_median": np.nanmedian(lobes, axis=0).tolist(),
                                      "pixels_with_lobes_fraction": float(np.mean(np.nansum(lobes, axis=1) > 0))}
    return out


def run(quick: bool, budget_s: float | None = BUDGET_S, resume: dict | None = None) -> dict:
    """The grid on every crop, the choices, and the shipped model on every stack.

    ``resume``: the result of an earlier run cut short by its budget; its crops and
    stacks are kept, not fitted again.
    """
    base = data_root()
    root = base / "DiLiGenT" / "pmsData_crop" if base is not None else None
    if root is None or not root.is_dir():
        return {"skipped": f"no DiLiGenT crops under {root or 'PHOTOSTEREO_DATA'}"}
    deadline = Deadline(budget_s)
    resume = resume or {}
    names = [n.removesuffix("PNG") for n in (root / "objects.txt").read_text().split()]
    if quick:
        names = [n for n in names if n in QUICK_CROPS]
    settings = SETTINGS if not quick else SETTINGS[:1]
    records, skipped = {}, []
    for name in names:
        if name in resume.get("objects", {}):
            records[name] = {key: resume["objects"][name][key] for key in ("grid", "runs")}
            continue
        if deadline.expired():
            skipped.append(name)
            continue
        stack = load_stack(root / f"{name}PNG")
        records[name] = {"grid": grid_errors(stack, settings),
                         "runs": timed_runs(stack, stack.normals_gt, stack.mask)}
    objects = list(records)
    tuned = choose(records, objects)
    for name in objects:
        held_out = choose(records, [n for n in objects if n != name]) if len(objects) > 1 else tuned
        records[name].update(held_out_choice=held_out, held_out=records[name]["grid"][held_out],
                             tuned=records[name]["grid"][tuned])
    others = {}
    extra = [("ball 16-bit", base / "DiLiGenT" / "pmsData" / "ballPNG")] if not quick else []
    extra += [("UW gray", base / "UW_psmImages" / "psmImages" / "gray.txt")] if not quick else []
    for label, path in extra:
        if label in resume.get("others", {}):
            others[label] = resume["others"][label]
            continue
        if not path.exists() or deadline.expired():
            skipped.append(label)
            continue
        stack = load_stack(path)
        truth, eval_mask = stack.normals_gt, stack.mask
        if label == "UW gray":
            from benchmarks.realdata import gray_truth

            truth, eval_mask, _ = gray_truth(stack.mask)
        others[label] = timed_runs(stack, truth, eval_mask)
    default = _key((CAUCHY_SCALE, LOBE_ALPHAS), MAX_TURN_DEG, MIN_RESIDUAL_GAIN)
    means = {"tuned": float(np.mean([r["tuned"] for r in records.values()])),
             "held_out": float(np.mean([r["held_out"] for r in records.values()]))}
    for model in ("lambertian", "lambertian-robust", "lambertian+specular"):
        means[model] = float(np.mean([r["runs"][model]["error"] for r in records.values()]))
    return {"objects": records, "others": others, "tuned_choice": tuned, "default": default,
            "settings": [{"scale": s, "alphas": list(a)} for s, a in settings], "turns_deg": list(TURNS),
            "gains": list(GAINS), "means": means, "skipped_for_time": skipped,
            "resumed": sorted(set(resume.get("objects", {})) | set(resume.get("others", {})))}


def _ratio(runs: dict, model: str) -> str:
    return f"{runs[model]['cpu_s'] / max(runs['lambertian']['cpu_s'], 1e-9):.0f}x"


def markdown(result: dict) -> str:
    if "skipped" in result:
        return f"Skipped: {result['skipped']}.\n"
    lines = [
        "Diffuse + specular lobes (`lambertian+specular`: Lambertian plus non-negative GGX lobes, Cauchy loss) "
        "on the DiLiGenT crops. *Held out*: the Cauchy scale, lobe widths and fallback rule (T, t) chosen on the "
        f"other crops; *tuned*: chosen on all of them ({result['tuned_choice']}); *shipped*: "
        f"`estimate_normals` with the defaults ({result['default']}). Mean angular error in degrees; CPU "
        "seconds (all threads of the process) relative to the official Lambertian baseline on the same stack.",
        "",
        "| object | lambertian | robust Lambertian | lobes, held out (choice) | lobes, tuned | lobes, shipped "
        "| shipped / Lambertian CPU | robust / Lambertian CPU |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in result["objects"].items():
        runs = r["runs"]
        lines.append(f"| {name} | {runs['lambertian']['error']:.2f} | {runs['lambertian-robust']['error']:.2f} | "
                     f"{r['held_out']:.2f} ({r['held_out_choice']}) | {r['tuned']:.2f} | "
                     f"{runs['lambertian+specular']['error']:.2f} | {_ratio(runs, 'lambertian+specular')} | "
                     f"{_ratio(runs, 'lambertian-robust')} |")
    m = result["means"]
    lines.append(f"| **mean** | **{m['lambertian']:.2f}** | **{m['lambertian-robust']:.2f}** | **{m['held_out']:.2f}** "
                 f"| **{m['tuned']:.2f}** | **{m['lambertian+specular']:.2f}** | | |")
    for name, runs in result.get("others", {}).items():
        lines.append(f"| {name} | {runs['lambertian']['error']:.2f} | {runs['lambertian-robust']['error']:.2f} | — | — "
                     f"| {runs['lambertian+specular']['error']:.2f} | {_ratio(runs, 'lambertian+specular')} | "
                     f"{_ratio(runs, 'lambertian-robust')} |")
    if result.get("skipped_for_time"):
        lines += ["", f"Not run (time budget): {', '.join(result['skipped_for_time'])}."]
    if result.get("resumed"):
        lines += ["", f"Kept from an earlier run of the same code cut short by its budget: "
                      f"{', '.join(result['resumed'])}."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="two crops, the default setting only")
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--budget", type=float, default=BUDGET_S,
                        help=f"seconds after which no new stack starts (default {BUDGET_S:g}; 0: none)")
    parser.add_argument("--resume", type=Path, help="keep the stacks of this earlier, cut-short result")
    args = parser.parse_args(argv)
    resume = json.loads(args.resume.read_text()) if args.resume else None
    result = run(args.quick, args.budget or None, resume)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(result, indent=2) + "\n")
    print(markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
