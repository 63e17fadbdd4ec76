"""The shape-aware pass on our own global-illumination renders of rough concave surfaces.

    python -m benchmarks.bench_gi --output benchmarks/results/external/bench_gi.json

The scenes are the Cycles renders of ``benchmarks/render_gi.py`` committed under
``tests/data/gi`` (Fujii-Oren-Nayar r = 0.8, up to four diffuse bounces, hard
cast shadows, 20 lights; the truth is read from each scene's ``truth/``). Each
is reconstructed with the official Lambertian baseline and with the default
model (``auto``) without the shape-aware pass, with it for cast shadows only,
with shadows and interreflections, and with ``--shape-aware auto`` (the pass
where the shape lights itself: the default of ``reconstruct`` and the command
line); and with the renderer's own model
(``fujii``) without and with the full pass. Reported per scene: the mean and
median angular error, the fraction of pixels off by more than 10 degrees, the
CPU seconds of the whole reconstruction (no mesh), the in-sample median
residual before and after the pass, and the held-out-light error
(:func:`photostereo.pipeline.held_out_light_error`, two folds) with and
without it, which say whether the pass pays when there is no truth.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks.common import REPO, write_json

SCENES_DIR = REPO / "tests" / "data" / "gi"
RUNS = (("lambertian", None), ("auto", None), ("auto", "shadows"), ("auto", "shadows+interreflections"),
        ("auto", "auto"), ("fujii", None), ("fujii", "shadows+interreflections"))
"""(model, shape_aware): ``("auto", "auto")``, the default, runs the passes where the first
estimate's shape lights itself (:func:`photostereo.pipeline.shape_aware_decision`)."""
DEFAULT = ("auto", "auto")
HELD_OUT = ("auto", (None, "shadows+interreflections"))
FOLDS = 2
FAR_DEG = 10.0


def load_scene(folder: Path):
    """The render as a stack, with the truth normals from ``truth/`` attached."""
    from photostereo.io import load_stack

    stack = load_stack(folder)
    return replace(stack, normals_gt=np.load(folder / "truth" / "normals.npy"))


def scene_record(stack, held_out: bool = True) -> dict:
    from photostereo.errors import PhotostereoWarning
    from photostereo.pipeline import held_out_light_error, reconstruct

    runs = {}
    for model, shape_aware in RUNS:
        start = time.process_time()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PhotostereoWarning)
            result = reconstruct(stack, model, shape_aware=shape_aware, make_mesh=False)
        seconds = time.process_time() - start
        error = result.error[stack.mask]
        info = result.estimate.info
        passes = info.get("shape_aware", {}).get("passes", [])
        label = f"{model} {shape_aware or 'single pass'}" + (" (default)" if (model, shape_aware) == DEFAULT else "")
        runs[label] = {
            "model": model, "shape_aware": shape_aware, "chosen": info["model"],
            "mean_deg": float(np.nanmean(error)), "median_deg": float(np.nanmedian(error)),
            "far_fraction": float(np.mean(~(error <= FAR_DEG))), "cpu_s": seconds,
            "passes": len(passes) - 1 if passes else 0,
            "residual_first": passes[0]["residual"] if passes else None,
            "residual_last": passes[-1]["residual"] if passes else None,
            "interreflected_fraction": passes[-1].get("interreflected_fraction") if passes else None,
            "roughness": info.get("roughness") if isinstance(info.get("roughness"), float) else None,
            "decision": info.get("shape_aware", {}).get("decision"),
        }
    record = {"runs": runs}
    if held_out:
        model, modes = HELD_OUT
        record["held_out"] = {}
        for mode in modes:
            start = time.process_time()
            figures = held_out_light_error(stack, model, mode, folds=FOLDS)
            record["held_out"][mode or "single pass"] = {**figures, "cpu_s": time.process_time() - start}
    return record


def run(quick: bool = False) -> dict:
    scenes = sorted(p.parent.parent.name for p in SCENES_DIR.glob("*/truth/scene.json"))
    if not scenes:
        return {"skipped": f"no renders under {SCENES_DIR} (python -m benchmarks.render_gi)"}
    if quick:
        scenes = scenes[:1]
    records = {}
    for name in scenes:
        folder = SCENES_DIR / name
        record = scene_record(load_scene(folder), held_out=not quick)
        record["scene"] = json.loads((folder / "truth" / "scene.json").read_text())
        records[name] = record
    return {"scenes": records, "far_deg": FAR_DEG, "folds": FOLDS}


def markdown(result: dict) -> str:
    if "skipped" in result:
        return f"Skipped: {result['skipped']}.\n"
    lines = [
        "Cycles renders of rough concave height fields (`benchmarks/render_gi.py`: Fujii–Oren–Nayar r = 0.8, "
        "albedo 0.7, four diffuse bounces, hard cast shadows, 20 lights, 128×128). Mean / median angular error "
        f"in degrees, the share of pixels off by more than {result['far_deg']:g}°, CPU seconds of the "
        "reconstruction (no mesh) and, for the shape-aware runs, the in-sample median residual before → after.",
        "",
        "| scene | run | chose | mean | median | > 10° | CPU s | residual |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, record in result["scenes"].items():
        for label, r in record["runs"].items():
            residual = (f"{r['residual_first']:.3g} → {r['residual_last']:.3g}"
                        if r["residual_first"] is not None else "")
            lines.append(f"| {name} | {label} | {r['chosen']} | {r['mean_deg']:.2f} | {r['median_deg']:.2f} | "
                         f"{r['far_fraction']:.1%} | {r['cpu_s']:.1f} | {residual} |")
    held = [(name, record["held_out"]) for name, record in result["scenes"].items() if "held_out" in record]
    if held:
        modes = list(held[0][1])
        lines += ["", f"Held-out-light error of `auto` ({result['folds']} folds over the lights; RMS of the "
                  "predicted images of the lights left out, relative to their mean):", "",
                  "| scene | " + " | ".join(modes) + " |", "|---|" + "---|" * len(modes)]
        for name, figures in held:
            lines.append(f"| {name} | " + " | ".join(f"{figures[m]['relative']:.2%}" for m in modes) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one scene, no held-out lights")
    parser.add_argument("--output", type=Path, required=True)
    args = parser.parse_args(argv)
    result = run(args.quick)
    write_json(args.output, result)  # NaN-safe, written whole or not at all
    print(markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
