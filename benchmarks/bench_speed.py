"""The everyday path against its floor (issue #20), side by side in one process.

    python -m benchmarks.bench_speed --output benchmarks/results/external/bench_speed.json

Each pair is measured interleaved (ours, then its floor, then ours again ...),
and the best of 7 runs of each is kept, so that the other load of the machine
weighs on both alike:

* ``load_stack`` of the 16-bit DiLiGenT ball (96 x 612x512 RGB PNG) against a bare
  threaded ``cv2.imread(IMREAD_UNCHANGED)`` of the same files (as many threads as
  the loader uses);
* ``estimate_normals(cat crop, "lambertian")`` and ``(..., "oren-nayar")`` (one σ
  for the scene) against the official baseline written bare in NumPy on the loaded
  stack: the mask's pixels gathered contiguously, grey by BT.601 clipped at 1,
  ``pinv(L) @ grey``, normalised. The same baseline on ``images[:, mask]`` (whose
  memory order makes the grey product several times slower) is recorded beside it;
* ``photostereo --help``, wall time of a fresh process, and what it imports
  (``python -X importtime -m photostereo.cli.main --help``: the top-level imports'
  cumulative time) against a budget, with the modules that cost most.

The official baseline's figures (mean angular error on the 16-bit ball and the ten
crops) are recomputed, for the record that the speed did not move them.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from benchmarks.common import REPO, data_root, machine_info

REPEATS = 7
IMPORT_BUDGET_S = 0.5
"""Start-up imports of the command line: the issue's bound on ``photostereo --help``."""
CROPS = ("ballPNG", "catPNG", "pot1PNG", "bearPNG", "pot2PNG", "buddhaPNG", "gobletPNG", "readingPNG", "cowPNG",
         "harvestPNG")


def best_interleaved(functions: dict, repeats: int) -> dict:
    """Seconds of each callable: the best of ``repeats`` rounds, each round calling every one once, in turn."""
    times: dict[str, list[float]] = {name: [] for name in functions}
    for _ in range(repeats):
        for name, function in functions.items():
            start = time.perf_counter()
            function()
            times[name].append(time.perf_counter() - start)
    return {name: min(values) for name, values in times.items()}


def bare_decode(paths: list[str], threads: int) -> list:
    import cv2

    with ThreadPoolExecutor(max_workers=threads) as pool:
        return list(pool.map(lambda path: cv2.imread(path, cv2.IMREAD_UNCHANGED), paths))


def bare_baseline(images: np.ndarray, mask: np.ndarray, lights: np.ndarray, contiguous: bool = True) -> np.ndarray:
    """The official DiLiGenT baseline in bare NumPy: (3, P) unit normals."""
    from photostereo.conventions import BT601_WEIGHTS

    k, h, w, c = images.shape
    colour = (np.take(images.reshape(k, h * w, c), np.flatnonzero(mask), axis=1) if contiguous
              else images[:, mask])
    grey = np.minimum(np.tensordot(colour, BT601_WEIGHTS.astype(np.float32), axes=([-1], [0])), 1.0)
    g = np.linalg.pinv(lights) @ grey
    return g / np.linalg.norm(g, axis=0)


def pair(ours: float, floor: float) -> dict:
    return {"ours_s": ours, "floor_s": floor, "ratio": ours / floor}


def measure_loading(root: Path, repeats: int) -> dict:
    from photostereo.io import default_threads, load_stack

    ball = root / "DiLiGenT" / "pmsData" / "ballPNG"
    paths = [str(ball / line.strip()) for line in (ball / "filenames.txt").read_text().splitlines() if line.strip()]
    load_stack(ball)  # imports and file cache warm for both
    best = best_interleaved({"ours": lambda: load_stack(ball), "floor": lambda: bare_decode(paths, default_threads())},
                            repeats)
    return {"stack": "DiLiGenT ballPNG, 16-bit, 96 x 612x512 RGB", "threads": default_threads(),
            **pair(best["ours"], best["floor"]), "done_when_ratio": 1.15}


def measure_estimation(root: Path, repeats: int) -> dict:
    from photostereo.estimate import estimate_normals
    from photostereo.io import load_stack

    stack = load_stack(root / "DiLiGenT" / "pmsData_crop" / "catPNG")
    lights = stack.light_directions
    for model in ("lambertian", "oren-nayar"):
        estimate_normals(stack, model)  # compiled kernels loaded
    best = best_interleaved({
        "lambertian": lambda: estimate_normals(stack, "lambertian"),
        "oren-nayar": lambda: estimate_normals(stack, "oren-nayar"),
        "floor": lambda: bare_baseline(stack.images, stack.mask, lights),
        "floor_on_images_mask": lambda: bare_baseline(stack.images, stack.mask, lights, contiguous=False),
    }, repeats)
    return {"stack": f"DiLiGenT catPNG crop, {stack.num_lights} lights x {int(stack.mask.sum())} pixels",
            "lambertian": {**pair(best["lambertian"], best["floor"]), "done_when_ratio": 1.5},
            "oren_nayar": {**pair(best["oren-nayar"], best["floor"]), "done_when_ratio": 8.0},
            "floor_on_images_mask_s": best["floor_on_images_mask"]}


def command_line() -> list[str]:
    script = Path(sys.executable).with_name("photostereo")
    return [str(script)] if script.exists() else [sys.executable, "-m", "photostereo.cli.main"]


def measure_help(repeats: int) -> dict:
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run([*command_line(), "--help"], check=True, capture_output=True)
        runs.append(time.perf_counter() - start)
    return {"command": "photostereo --help", "best_s": min(runs), "median_s": float(np.median(runs)),
            "done_when_s": 0.5}


def parse_importtime(text: str) -> list[dict]:
    """Rows of ``-X importtime`` output: module, self and cumulative seconds."""
    rows = []
    for line in text.splitlines():
        found = re.match(r"import time:\s+(\d+) \|\s+(\d+) \| (\s*)(\S+)", line)
        if found:
            rows.append({"module": found.group(4), "depth": len(found.group(3)) // 2,
                         "self_s": int(found.group(1)) / 1e6, "cumulative_s": int(found.group(2)) / 1e6})
    return rows


def measure_imports(repeats: int, top: int = 8) -> dict:
    """What ``photostereo --help`` imports: all of its imports' time, the best of ``repeats``, and the heaviest."""
    best = None
    for _ in range(repeats):
        proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "photostereo.cli.main", "--help"],
                              check=True, capture_output=True, text=True, cwd=REPO)
        rows = [r for r in parse_importtime(proc.stderr) if r["depth"] == 0]  # each top-level import once
        total = sum(r["cumulative_s"] for r in rows)
        if best is None or total < best[0]:
            best = (total, rows)
    total, rows = best
    heaviest = sorted(rows, key=lambda r: -r["cumulative_s"])[:top]
    return {"command": "python -X importtime -m photostereo.cli.main --help", "total_s": total,
            "budget_s": IMPORT_BUDGET_S, "within_budget": total <= IMPORT_BUDGET_S,
            "heaviest": [{k: r[k] for k in ("module", "self_s", "cumulative_s")} for r in heaviest]}


def baseline_figures(root: Path) -> dict:
    from photostereo.estimate import estimate_normals
    from photostereo.evaluate import evaluate_normals
    from photostereo.io import load_stack

    figures = {}
    for name, folder in [("ballPNG 16-bit", root / "DiLiGenT" / "pmsData" / "ballPNG"),
                         *((crop, root / "DiLiGenT" / "pmsData_crop" / crop) for crop in CROPS)]:
        stack = load_stack(folder)
        figures[name] = evaluate_normals(estimate_normals(stack, "lambertian").normals, stack.normals_gt,
                                         stack.mask)["mean"]
    figures["mean of the ten crops"] = float(np.mean([figures[c] for c in CROPS]))
    return figures


def markdown(result: dict) -> str:
    """The report's table: each step against its floor."""
    lines = [f"Measured in one process, interleaved, the best of {result['repeats']} "
             f"(`{result['command']}`):", "",
             "| step | ours | floor | ratio | done when |", "|---|---|---|---|---|"]
    load, est = result.get("loading"), result.get("estimation")
    if load:
        lines.append(f"| `load_stack` ({load['stack']}) | {load['ours_s'] * 1e3:.0f} ms | bare threaded `cv2.imread`, "
                     f"{load['floor_s'] * 1e3:.0f} ms | {load['ratio']:.2f}× | ≤ {load['done_when_ratio']}× |")
    if est:
        for key, name in (("lambertian", "lambertian"), ("oren_nayar", "oren-nayar (scene σ)")):
            row = est[key]
            lines.append(f"| `estimate_normals(cat, \"{name}\")` | {row['ours_s'] * 1e3:.0f} ms | bare NumPy baseline, "
                         f"{row['floor_s'] * 1e3:.0f} ms | {row['ratio']:.2f}× | ≤ {row['done_when_ratio']}× |")
    helps = result["help"]
    lines.append(f"| `photostereo --help` | {helps['best_s']:.2f} s (median {helps['median_s']:.2f} s) | – | – "
                 f"| < {helps['done_when_s']} s |")
    imports = result["imports"]
    lines.append(f"| imports of `photostereo --help` (`-X importtime`) | {imports['total_s']:.3f} s | – | – "
                 f"| ≤ {imports['budget_s']} s budget |")
    lines += ["", "Heaviest of those imports (cumulative): " + ", ".join(
        f"`{r['module']}` {r['cumulative_s'] * 1e3:.1f} ms" for r in imports["heaviest"]) + "."]
    if est:
        lines += ["", f"The bare baseline on `images[:, mask]` (the mask gathered in the stack's memory order) "
                      f"takes {est['floor_on_images_mask_s'] * 1e3:.0f} ms."]
    if result.get("baseline_figures"):
        lines += ["", "Official baseline, mean angular error (°): " + ", ".join(
            f"{name} {value:.3f}" for name, value in result["baseline_figures"].items()) + "."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 repeats, no real-data figures: a smoke test")
    parser.add_argument("--output", type=Path, help="JSON file (default: stdout)")
    args = parser.parse_args(argv)
    repeats = 2 if args.quick else REPEATS
    root = data_root()
    command = "python -m benchmarks.bench_speed" + (" --quick" if args.quick else "")
    result = {"benchmark": "the everyday path against its floor (issue #20)", "command": command,
              "repeats": repeats, "machine": machine_info(),
              "environment": {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS",
                                                              "NUMBA_NUM_THREADS")}}
    if root is not None:
        result["loading"] = measure_loading(root, repeats)
        result["estimation"] = measure_estimation(root, repeats)
        if not args.quick:
            result["baseline_figures"] = baseline_figures(root)
    result["help"] = measure_help(repeats)
    result["imports"] = measure_imports(repeats)
    text = json.dumps(result, indent=2)
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(text + "\n")
    else:
        print(text)
    print(markdown(result), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
