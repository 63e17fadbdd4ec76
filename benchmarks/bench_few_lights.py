"""Few lights: the ten DiLiGenT crops under 6, 10 and 20 of their 96 lights.

    python -m benchmarks.bench_few_lights --output benchmarks/results/external/bench_few_lights.json

A capture of our users has far fewer lights than DiLiGenT's 96. For each crop and
each count, two sets of lights are drawn at random (a fixed seed per crop, the
same sets for every method), and the official baseline (``lambertian``), robust
Lambertian and the default (``estimate_normals(stack)``, ``auto``) are fitted on
the stack of those lights alone. The error is DiLiGenT's: the mean angle over the
mask, a pixel left without a normal counted at 90 degrees (its share is given
beside). ``--quick`` runs two crops under 6 lights, one draw.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from benchmarks.common import data_root
from photostereo.estimate import estimate_normals
from photostereo.evaluate import angular_error
from photostereo.io import load_stack

CROPS = ("ball", "cat", "pot1", "bear", "pot2", "buddha", "goblet", "reading", "cow", "harvest")
COUNTS = (6, 10, 20)
DRAWS = 2
METHODS = {"baseline": "lambertian", "robust": "lambertian-robust", "default": "auto"}


def with_lights(stack, lights: np.ndarray):
    """The stack of the lights ``lights`` ((L,) int indices) alone."""
    return dataclasses.replace(stack, images=np.ascontiguousarray(stack.images[lights]),
                               light_directions=stack.light_directions[lights],
                               light_intensities=stack.light_intensities[lights],
                               saturated=stack.saturated[lights], dark=stack.dark[lights])


def score(stack, estimate) -> tuple[dict, np.ndarray, np.ndarray]:
    """The figures of one estimate, and its (P,) errors and whether each pixel has a normal."""
    errors = angular_error(estimate.normals, stack.normals_gt, stack.mask)[stack.mask]
    has_normal = np.all(np.isfinite(estimate.normals[stack.mask]), axis=1)
    return {"mean_deg": float(errors.mean()), "missing_share": float(1.0 - has_normal.mean())}, errors, has_normal


def run(crops=CROPS, counts=COUNTS, draws=DRAWS) -> dict:
    root = data_root() / "DiLiGenT" / "pmsData_crop"
    records = []
    for crop_index, crop in enumerate(crops):
        stack = load_stack(root / f"{crop}PNG")
        rng = np.random.default_rng(crop_index)
        for count in counts:
            for draw in range(draws):
                lights = np.sort(rng.choice(stack.num_lights, count, replace=False))
                sub = with_lights(stack, lights)
                record = {"crop": crop, "lights": count, "draw": draw, "light_indices": lights.tolist()}
                errors, answered = {}, np.ones(int(stack.mask.sum()), dtype=bool)
                for name, model in METHODS.items():
                    start = time.process_time()
                    estimate = estimate_normals(sub, model)
                    seconds = time.process_time() - start
                    figures, errors[name], has_normal = score(sub, estimate)
                    answered &= has_normal
                    record[name] = {**figures, "cpu_s": seconds, "model": estimate.info.get("model", model)}
                for name in METHODS:  # where every method has a normal: the normals' quality alone
                    record[name]["mean_deg_answered"] = float(errors[name][answered].mean())
                records.append(record)
    summary = {}
    for count in counts:
        rows = [r for r in records if r["lights"] == count]
        summary[str(count)] = {name: {"mean_deg": float(np.mean([r[name]["mean_deg"] for r in rows])),
                                      "mean_deg_answered": float(np.mean([r[name]["mean_deg_answered"]
                                                                          for r in rows])),
                                      "missing_share": float(np.mean([r[name]["missing_share"] for r in rows])),
                                      "worse_than_baseline": int(sum(r[name]["mean_deg"] > r["baseline"]["mean_deg"]
                                                                     for r in rows))}
                               for name in METHODS}
        summary[str(count)]["runs"] = len(rows)
    return {"crops": list(crops), "counts": list(counts), "draws": draws, "records": records, "summary": summary}


def markdown(result: dict) -> str:
    """The report's part: per light count, each method's mean error over the crops and draws."""
    lines = [f"{len(result['crops'])} DiLiGenT crops under few of their 96 lights: for each crop and count, "
             f"{result['draws']} random draw(s) of lights (fixed seeds), the same for every method. Mean angular "
             "error over the mask, a pixel without a normal counted at 90° (DiLiGenT's rule); "
             "\"worse\": runs whose error exceeds the official baseline's on the same lights. In brackets, the "
             "mean over the pixels that every method gave a normal: the normals' quality apart from the pixels "
             "left without one (lit by fewer than 3 of the lights).", "",
             "| lights | runs | baseline | robust Lambertian | default (`auto`) | worse than baseline (robust, default) "
             "| pixels without a normal (robust, default) |", "|---|---|---|---|---|---|---|"]
    for count, row in result["summary"].items():
        cells = [f"{row[name]['mean_deg']:.2f}° ({row[name]['mean_deg_answered']:.2f}°)"
                 for name in ("baseline", "robust", "default")]
        lines.append(f"| {count} | {row['runs']} | {' | '.join(cells)} | {row['robust']['worse_than_baseline']}, "
                     f"{row['default']['worse_than_baseline']} | {100 * row['robust']['missing_share']:.2f}%, "
                     f"{100 * row['default']['missing_share']:.2f}% |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=None)
    parser.add_argument("--quick", action="store_true", help="two crops under 6 lights, one draw")
    args = parser.parse_args(argv)
    result = run(("cat", "pot1"), (6,), 1) if args.quick else run()
    text = json.dumps(result, indent=1)
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(text + "\n")
    else:
        print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
