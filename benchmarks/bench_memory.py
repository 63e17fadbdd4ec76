"""Peak resident memory of ``photostereo reconstruct`` against image size.

Each case renders a synthetic stack (K lights, 16-bit RGB PNG, a full-frame smooth
surface, so every pixel is estimated, integrated and meshed) into a temporary
folder, runs the whole reconstruction in a fresh subprocess under a ``--memory``
budget, and records the child's peak resident memory (``getrusage`` ru_maxrss),
the peak during each stage (VmRSS sampled every 50 ms), the wall time of each
stage, and whether the stack was estimated in memory or in bands from the
on-disk cache. The temporary folder is deleted afterwards. Writes JSON.

Usage::

    python -m benchmarks.bench_memory                       # 256x192 ... 2000x1500, 96 lights
    python -m benchmarks.bench_memory --sizes 4000x3000     # the issue's case: minutes, ~15 GB of disk
    python -m benchmarks.bench_memory --sizes 1000x750 --lights 24 --memory 2G --out /tmp/m.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "benchmarks" / "results" / "memory.json"
DEFAULT_SIZES = "256x192,512x384,1000x750,2000x1500"


# ------------------------------------------------------------------ the scene


def grid_lights(count: int, max_polar_deg: float = 50.0) -> np.ndarray:
    """(count, 3) unit directions on a golden-angle spiral within a cone about +z."""
    i = np.arange(count) + 0.5
    cos_max = np.cos(np.radians(max_polar_deg))
    z = 1.0 - (1.0 - cos_max) * i / count
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt(1.0 - z**2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def surface(width: int, height: int):
    """Unit normals (H, W, 3) float32 of a full-frame smooth surface and an RGB albedo (H, W, 3) float32."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    x = x / width - 0.5
    y = 0.5 - y / height
    wave = 2 * np.pi * 6
    # z = 0.04 sin(wave x) cos(wave y) + 0.3 (x^2 + y^2), in units of the image width.
    p = 0.04 * wave * np.cos(wave * x) * np.cos(wave * y) + 0.6 * x
    q = -0.04 * wave * np.sin(wave * x) * np.sin(wave * y) + 0.6 * y
    del y
    normals = np.stack([-p, -q, np.ones_like(p)], axis=2)
    normals /= np.linalg.norm(normals, axis=2, keepdims=True)
    albedo = np.stack([0.55 + 0.25 * np.sin(9 * x + c) for c in (0.0, 2.0, 4.0)], axis=2).astype(np.float32)
    return normals, albedo


def write_stack(folder: Path, width: int, height: int, lights: int, threads: int = 2) -> dict:
    """A DiLiGenT-layout stack in ``folder``; returns its size on disk and the seconds taken."""
    import cv2

    start = time.perf_counter()
    folder.mkdir(parents=True, exist_ok=True)
    normals, albedo = surface(width, height)
    dirs = grid_lights(lights)
    names = [f"{i + 1:03d}.png" for i in range(lights)]

    def render(i):
        shade = np.maximum(normals @ dirs[i].astype(np.float32), 0.0)
        raw = np.round(np.clip(albedo * shade[:, :, None] * 0.95, 0.0, 1.0) * 65535).astype(np.uint16)
        if not cv2.imwrite(str(folder / names[i]), raw[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 1]):
            raise OSError(f"cannot write {folder / names[i]}")

    with ThreadPoolExecutor(threads) as pool:
        list(pool.map(render, range(lights)))
    (folder / "filenames.txt").write_text("\n".join(names) + "\n")
    np.savetxt(folder / "light_directions.txt", dirs, fmt="%.10f")
    np.savetxt(folder / "light_intensities.txt", np.ones((lights, 3)), fmt="%.1f")
    return {"disk_bytes": sum(p.stat().st_size for p in folder.iterdir()),
            "seconds": time.perf_counter() - start}


# ------------------------------------------------------------------ the child


def _rss_bytes() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def child(argv: list[str]) -> None:
    """Run ``photostereo`` with ``argv`` here; print the peak RSS overall and per stage as JSON."""
    from photostereo.cli import progress
    from photostereo.cli.main import main

    stage_peaks: dict[str, int] = {}
    current = ["startup"]
    stop = threading.Event()

    def sample():
        while not stop.is_set():
            rss = _rss_bytes()
            stage_peaks[current[0]] = max(stage_peaks.get(current[0], 0), rss)
            stop.wait(0.05)

    original = progress.Progress.stage

    def stage(self, name, what):
        outer = current[0]
        current[0] = name
        try:
            with original(self, name, what) as value:
                yield value
        finally:
            current[0] = outer

    progress.Progress.stage = __import__("contextlib").contextmanager(stage)
    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    code = main(argv)
    stop.set()
    sampler.join()
    print(json.dumps({"exit": code, "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
                      "stage_peak_rss_bytes": stage_peaks}))


def run_case(width: int, height: int, lights: int, memory: str, integrator: str, model: str, tmp_root: Path) -> dict:
    work = Path(tempfile.mkdtemp(prefix="bench-memory-", dir=tmp_root))
    try:
        stack = work / "stack"
        made = write_stack(stack, width, height, lights)
        out = work / "out"
        argv = ["reconstruct", str(stack), "-o", str(out), "--memory", memory, "--integrator", integrator,
                "--model", model]
        start = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "benchmarks.bench_memory", "--child", *argv],
                              cwd=REPO, capture_output=True, text=True)
        wall = time.perf_counter() - start
        if proc.returncode != 0 or not proc.stdout.strip():
            return {"width": width, "height": height, "lights": lights, "error": proc.stderr.strip()[-2000:]}
        measured = json.loads(proc.stdout.strip().splitlines()[-1])
        report = json.loads((out / "report.json").read_text()) if (out / "report.json").exists() else {}
        estimation = report.get("estimation", {})
        return {
            "width": width, "height": height, "lights": lights, "pixels": width * height,
            "raw_stack_bytes": lights * width * height * 3 * 2, "png_bytes": made["disk_bytes"],
            "render_seconds": round(made["seconds"], 1), "memory_option": memory, "integrator": integrator,
            "model": model, "fitted_model": estimation.get("model"),
            "exit": measured["exit"], "peak_rss_bytes": measured["peak_rss_bytes"],
            "peak_rss_gib": round(measured["peak_rss_bytes"] / 2**30, 3),
            "stage_peak_rss_gib": {k: round(v / 2**30, 3) for k, v in measured["stage_peak_rss_bytes"].items()},
            "banded": report.get("parameters", {}).get("tile_rows") is not None,
            "rows_per_band": report.get("parameters", {}).get("tile_rows"),
            "bands": estimation.get("tiles"),
            "stage_seconds": {k: round(v, 2) for k, v in report.get("timings_s", {}).items()},
            "wall_seconds": round(wall, 1),
            "valid_pixels": report.get("pixels", {}).get("valid"),
            "stderr_tail": proc.stderr.strip().splitlines()[-3:],
        }
    finally:
        shutil.rmtree(work, ignore_errors=True)


def machine() -> dict:
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    return {"python": platform.python_version(), "cpus": os.cpu_count(), "memory_gib": round(mem / 2**30, 1),
            "platform": platform.platform()}


def markdown(result: dict) -> str:
    """A BENCHMARKS.md table of the cases: size, path, bands, peak RSS overall and per stage, seconds."""
    lines = ["| image | lights | model | raw stack | path (rows/band) | integrator | peak RSS | estimation "
             "| integration | mesh | total s |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in result["cases"]:
        if "error" in c:
            lines.append(f"| {c['width']}x{c['height']} | {c['lights']} | {c.get('model', '')} | | failed | | | | | | |")
            continue
        stages = c["stage_peak_rss_gib"]
        path = f"bands ({c['rows_per_band']})" if c["banded"] else "in memory"
        lines.append(f"| {c['width']}x{c['height']} | {c['lights']} | {c.get('model', 'lambertian-robust')} "
                     f"| {c['raw_stack_bytes'] / 2**30:.2f} GiB | {path} "
                     f"| {c.get('integrator', 'lsq')} | **{c['peak_rss_gib']:.2f} GiB** | {stages.get('normals', 0):.2f} "
                     f"| {stages.get('integrate', 0):.2f} | {stages.get('mesh', 0):.2f} | {c['stage_seconds'].get('total', 0):.0f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default=DEFAULT_SIZES, help="WxH list (default: %(default)s)")
    parser.add_argument("--lights", type=int, default=96)
    parser.add_argument("--memory", default="8G", help="the --memory budget given to reconstruct")
    parser.add_argument("--integrator", default="lsq")
    parser.add_argument("--model", default="lambertian-robust", help="the --model given to reconstruct")
    parser.add_argument("--tmp", default=tempfile.gettempdir(), help="where the stacks are rendered")
    parser.add_argument("--out", default=str(DEFAULT_OUT), help="JSON file (cases are merged by size)")
    parser.add_argument("--markdown", action="store_true", help="print the table of --out and exit")
    args = parser.parse_args(argv)
    if args.markdown:
        print(markdown(json.loads(Path(args.out).read_text())))
        return 0
    sizes = [tuple(int(v) for v in s.lower().split("x")) for s in args.sizes.split(",")]
    out = Path(args.out)
    previous = json.loads(out.read_text()) if out.exists() else {}
    cases = {(c["width"], c["height"], c["lights"], c.get("model", "lambertian-robust")): c
             for c in previous.get("cases", [])}
    for width, height in sizes:
        need = 2.3 * args.lights * width * height * 3 * 2  # PNGs, raw cache, outputs
        free = shutil.disk_usage(args.tmp).free
        if free < need:
            print(f"skipping {width}x{height}: needs ~{need / 2**30:.1f} GiB in {args.tmp}, {free / 2**30:.1f} free")
            continue
        print(f"{width}x{height}x{args.lights} ...", flush=True)
        case = run_case(width, height, args.lights, args.memory, args.integrator, args.model, Path(args.tmp))
        cases[(width, height, args.lights, args.model)] = case
        print(json.dumps({k: case.get(k) for k in ("peak_rss_gib", "stage_peak_rss_gib", "banded",
                                                   "rows_per_band", "stage_seconds", "error")}), flush=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {"benchmark": "peak resident memory of photostereo reconstruct against image size",
              "machine": machine(),
              "cases": sorted(cases.values(), key=lambda c: (c.get("model", ""), c["lights"], c["width"] * c["height"]))}
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        child(sys.argv[2:])
    else:
        sys.exit(main())
