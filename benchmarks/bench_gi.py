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
COST_SCALES = (1, 2, 4)
"""The bowl's truth enlarged 1x, 2x and 4x (each pixel repeated, heights scaled) for the cost
of the one-bounce estimate on the passes' grid against between all pixels."""
ALL_PIXELS_UP_TO = 2
"""Between all pixels only up to this scale: its cost grows with the fourth power of it."""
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


def bounce_cost(folder: Path, scales=COST_SCALES) -> list[dict]:
    """Wall seconds of :func:`~photostereo.visibility.cast_shadow_masks` and of
    :func:`~photostereo.visibility.interreflection` on the passes' grid
    (:data:`~photostereo.pipeline.SHAPE_AWARE_GRID_PIXELS`) and between all pixels, on the
    render's true shape enlarged, with the mean absolute difference of the two bounces."""
    from photostereo.io import load_stack
    from photostereo.pipeline import SHAPE_AWARE_GRID_PIXELS
    from photostereo.visibility import cast_shadow_masks, grid_stride, interreflection

    stack = load_stack(folder)
    height = np.load(folder / "truth" / "height.npy").astype(np.float64)
    normals = np.load(folder / "truth" / "normals.npy").astype(np.float64)
    lights = stack.light_directions
    # the compiled kernels loaded before anything is timed
    interreflection(height, normals, np.full(stack.mask.shape, 0.6), lights, stack.mask,
                    cast_shadow_masks(height, lights, stack.mask), stride=2)
    rows = []
    for scale in scales:
        z = np.kron(height, np.ones((scale, scale))) * scale
        n = np.repeat(np.repeat(normals, scale, axis=0), scale, axis=1)
        mask = np.kron(stack.mask, np.ones((scale, scale), dtype=bool))
        albedo = np.full(mask.shape, 0.6)
        start = time.perf_counter()
        shadowed = cast_shadow_masks(z, lights, mask)
        shadows_s = time.perf_counter() - start
        stride = grid_stride(int(mask.sum()), SHAPE_AWARE_GRID_PIXELS)
        start = time.perf_counter()
        grid = interreflection(z, n, albedo, lights, mask, shadowed, stride=stride)
        row = {"scale": scale, "pixels": int(mask.sum()), "lights": len(lights), "shadows_s": shadows_s,
               "stride": stride, "grid_s": time.perf_counter() - start, "all_pixels_s": None, "deviation": None}
        if scale <= ALL_PIXELS_UP_TO:
            start = time.perf_counter()
            every = interreflection(z, n, albedo, lights, mask, shadowed, patch=4 * stride)
            row["all_pixels_s"] = time.perf_counter() - start
            row["deviation"] = float(np.abs(grid - every)[:, mask].mean() / every[:, mask].mean())
        rows.append(row)
    return rows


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
    cost = bounce_cost(SCENES_DIR / "bowl", COST_SCALES[:2] if quick else COST_SCALES) if "bowl" in scenes else []
    return {"scenes": records, "far_deg": FAR_DEG, "folds": FOLDS, "bounce_cost": cost}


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
    if result.get("bounce_cost"):
        lines += ["", "Cost of the passes' light transport on the bowl's true shape enlarged (wall seconds, every "
                  "pixel repeated): the cast shadows, and the one bounce on the passes' grid of about "
                  "4096 pixels (`SHAPE_AWARE_GRID_PIXELS`) against between all pixels, with patches of the "
                  "same size in pixels; deviation: the grid's mean absolute difference from all pixels, relative "
                  "to their mean.", "",
                  "| size | pixels | shadows s | grid stride | grid s | all pixels s | deviation |",
                  "|---|---|---|---|---|---|---|"]
        for row in result["bounce_cost"]:
            every = "" if row["all_pixels_s"] is None else f"{row['all_pixels_s']:.2f}"
            deviation = "" if row["deviation"] is None else f"{row['deviation']:.1%}"
            side = int(round(np.sqrt(row["pixels"])))
            lines.append(f"| {side}×{side} | {row['pixels']} | {row['shadows_s']:.2f} | {row['stride']} | "
                         f"{row['grid_s']:.2f} | {every} | {deviation} |")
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
