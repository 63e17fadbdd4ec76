"""``photostereo reconstruct STACK -o OUTDIR``: the main job, and the OUTDIR layout."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from photostereo.cli.progress import Progress

OUTPUT_FILES = {
    "normals.npy": "(H, W, 3) float32 unit normals, camera frame (x right, y up, z to camera), NaN outside",
    "normals.png": "16-bit RGB, n * 0.5 + 0.5",
    "albedo.npy": "(H, W, C) float32 per-channel albedo, NaN outside",
    "albedo.png": "16-bit, albedo scaled by its 99.5th percentile",
    "height.npy": "(H, W) float32 height in pixel units along +z, NaN outside",
    "valid.npy": "(H, W) bool, pixels whose normal could be estimated",
    "mesh.ply": "binary PLY, albedo as vertex colours",
    "report.json": "model, parameters, timings, counts, errors",
}


def add_stack_arguments(parser) -> None:
    """The options that say how to read a stack (shared with `compare`)."""
    parser.add_argument("stack", metavar="STACK",
                        help="a DiLiGenT-layout folder, a UW listing (<object>.txt), or a folder of images with a lights file")
    parser.add_argument("--lights", metavar="PATH",
                        help="light directions file, or a calibration folder from `photostereo calibrate`")
    parser.add_argument("--intensities", metavar="FILE", help="per-light (and per-channel) intensities file")
    parser.add_argument("--mask", metavar="FILE", help="mask image (white = object)")
    parser.add_argument("--srgb", action="store_true", help="linearise sRGB-encoded 8-bit images")


def register(subparsers) -> None:
    from photostereo.estimate import MODELS

    p = subparsers.add_parser("reconstruct", help="normals, albedo, height and mesh from an image stack",
                              description="Reconstruct normals, albedo (roughness), a height map and a mesh.")
    add_stack_arguments(p)
    p.add_argument("-o", "--output", required=True, metavar="OUTDIR", help="output folder (created)")
    p.add_argument("--model", default="lambertian-robust", choices=MODELS, help="reflectance model (default: %(default)s)")
    p.add_argument("--integrator", default="lsq", choices=("lsq", "dct", "fc", "bilateral"),
                   help="normal integration method (default: %(default)s)")
    p.add_argument("--roughness-mode", default="scene", choices=("scene", "pixel"),
                   help="rough models: one roughness for the scene or one per pixel (default: %(default)s)")
    p.add_argument("--max-iter", type=int, metavar="N", help="iteration limit of the rough solvers")
    p.add_argument("--mesh-format", default="ply", choices=("ply", "obj", "stl", "glb"), help="mesh file type")
    p.add_argument("--tile-pixels", type=int, metavar="N", help="estimate in tiles of N pixels (bounds memory)")
    p.add_argument("--force", action="store_true", help="replace a non-empty OUTDIR")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


def load_from_args(args, progress: Progress):
    from photostereo.io import load_stack

    with progress.stage("load", f"loading {args.stack}"):
        stack = load_stack(args.stack, lights=args.lights, intensities=args.intensities, mask=args.mask,
                           srgb=args.srgb)
    progress.say(f"{stack.num_lights} lights, {stack.shape[1]}x{stack.shape[0]} px, "
                 f"{int(stack.mask.sum())} in the mask, {stack.bit_depth}-bit, {stack.num_channels} channel(s)")
    return stack


def run(args) -> int:
    from photostereo.errors import PhotostereoError
    from photostereo.io import atomic_directory
    from photostereo.pipeline import reconstruct

    if args.max_iter is not None and args.max_iter < 1:
        raise PhotostereoError(f"--max-iter: must be at least 1, got {args.max_iter}")
    if args.tile_pixels is not None and args.tile_pixels < 1:
        raise PhotostereoError(f"--tile-pixels: must be at least 1, got {args.tile_pixels}")
    out = Path(args.output)
    # Refuse a non-empty OUTDIR before any work is done.
    if out.is_dir() and any(out.iterdir()) and not args.force:
        raise PhotostereoError(f"{out}: output folder is not empty (use --force to overwrite)")
    progress = Progress(quiet=args.quiet)
    start = time.perf_counter()
    stack = load_from_args(args, progress)
    options = {"roughness_mode": args.roughness_mode, "max_iter": args.max_iter,
               "tile_pixels": args.tile_pixels}
    result = reconstruct(stack, args.model, args.integrator, estimate_options=options, progress=progress)
    with progress.stage("write", f"writing {out}"):
        with atomic_directory(out, force=args.force) as tmp:
            write_outputs(tmp, stack, result, args, progress.timings, time.perf_counter() - start)
    if result.error_stats is not None:
        s = result.error_stats
        progress.say(f"angular error: mean {s['mean']:.2f} deg, median {s['median']:.2f} deg")
    return 0


def write_outputs(folder: Path, stack, result, args, timings: dict, seconds: float) -> None:
    """Write every output file of a reconstruction into ``folder``."""
    from photostereo.conventions import normals_to_rgb16
    from photostereo.evaluate import error_map_rgb
    from photostereo.io import write_image, write_json, write_npy
    from photostereo.mesh import export_mesh
    from photostereo.pipeline import albedo_colours

    est = result.estimate
    write_npy(folder / "normals.npy", est.normals)
    write_image(folder / "normals.png", normals_to_rgb16(est.normals))
    write_npy(folder / "albedo.npy", est.albedo)
    albedo16 = np.round(albedo_colours(est.albedo) * 65535).astype(np.uint16)
    write_image(folder / "albedo.png", albedo16 if albedo16.shape[2] == 3 else albedo16[:, :, 0])
    write_npy(folder / "height.npy", result.height.astype(np.float32))
    write_npy(folder / "valid.npy", est.valid)
    for name in ("roughness", "residual", "uncertainty"):
        values = getattr(est, name)
        if values is not None and (name != "roughness" or args.model not in ("lambertian", "lambertian-robust")):
            write_npy(folder / f"{name}.npy", values)
    if est.roughness is not None:
        r = np.nan_to_num(est.roughness)
        top = max(float(np.nanmax(est.roughness)) if np.isfinite(est.roughness).any() else 1.0, 1e-6)
        write_image(folder / "roughness.png", np.round(np.clip(r / top, 0, 1) * 65535).astype(np.uint16))
    if result.error is not None:
        write_npy(folder / "error.npy", result.error.astype(np.float32))
        write_image(folder / "error.png", error_map_rgb(result.error))
    export_mesh(result.mesh, folder / f"mesh.{args.mesh_format}")
    write_json(folder / "report.json", build_report(stack, result, args, timings, seconds))


def _jsonable(value):
    if dataclasses.is_dataclass(value):
        value = {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()
                if not (isinstance(v, np.ndarray) and v.size > 16)}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def build_report(stack, result, args, timings: dict, seconds: float) -> dict:
    """The ``report.json`` contents."""
    from photostereo import __version__, conventions

    est = result.estimate
    return _jsonable({
        "photostereo": __version__,
        "command": "reconstruct",
        "model": args.model,
        "integrator": args.integrator,
        "parameters": {"roughness_mode": args.roughness_mode, "max_iter": args.max_iter,
                       "tile_pixels": args.tile_pixels, "srgb": args.srgb},
        "frame": conventions.__doc__.split("\n\n")[1].strip().splitlines()[0],
        "stack": {**stack.source, "images": len(stack.source.get("images", [])),
                  "lights": stack.num_lights, "height": stack.shape[0], "width": stack.shape[1],
                  "channels": stack.num_channels, "bit_depth": stack.bit_depth,
                  "mask_pixels": int(stack.mask.sum()),
                  "saturated_observations": int(stack.saturated[:, stack.mask].sum()),
                  "dark_observations": int(stack.dark[:, stack.mask].sum())},
        "pixels": {"mask": int(stack.mask.sum()), "valid": int(est.valid.sum()),
                   "invalid": int((stack.mask & ~est.valid).sum())},
        "estimation": est.info,
        "integration": result.integration,
        "timings_s": {**timings, "total": seconds},
        "errors_deg": result.error_stats,
        "outputs": OUTPUT_FILES,
    })
