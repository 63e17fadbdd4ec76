"""``photostereo integrate NORMALS -o OUTDIR``: a height map and a mesh from a normal map."""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import numpy as np

from photostereo.cli.main import SUBCOMMANDS
from photostereo.cli.numbers import number
from photostereo.cli.progress import warn_integration_parts, warn_integration_unconverged
from photostereo.errors import PhotostereoError, PhotostereoWarning

MAT_KEY = "Normal_gt"  # the variable of DiLiGenT's Normal_gt.mat

OUTPUT_FILES = {
    "height.npy": "(H, W) float32 height in pixel units along +z (camera frame z with --K), NaN outside",
    "depth.npy": "with --K only: (H, W) float32 depth along the optical axis, NaN outside",
    "weights.npy": "bilateral only: (4, H, W) float32 weights of the right, left, up and down equations",
    "mesh.ply": "the surface over the mask (mesh.<format> with --mesh-format)",
    "report.json": "method, options, iterations, residual, timings, pixel count",
}


def register(subparsers) -> None:
    from photostereo.integrate import METHODS

    p = subparsers.add_parser(
        "integrate", help=SUBCOMMANDS["integrate"],
        description="Integrate a normal map (camera frame: x right, y up, z toward the camera) into a "
                    "height map, or a depth map under a pinhole camera with --K, and mesh it.",
    )
    p.add_argument("normals", metavar="NORMALS",
                   help="(H, W, 3) normals: a .npy file (e.g. normals.npy of `reconstruct`) or a .mat file")
    p.add_argument("--mask", metavar="FILE",
                   help="mask image (white = object) or (H, W) bool .npy (default: where the normals are finite "
                        "and non-zero)")
    p.add_argument("--method", default="lsq", choices=METHODS,
                   help="lsq: masked least squares, free boundary; dct / fc: Poisson by DCT / Frankot-Chellappa "
                        "on the mask's bounding box (milliseconds); bilateral: keeps depth discontinuities "
                        "(default: %(default)s)")
    p.add_argument("--K", metavar="FILE",
                   help="3x3 camera matrix (OpenCV layout, text or .npy) for a perspective camera: depth by "
                        "integrating log-depth (--method lsq or bilateral), mesh vertices back-projected")
    p.add_argument("--mean-depth", action=number(float), metavar="D",
                   help="with --K: the mean depth over the mask, which the normals cannot tell (default: fx)")
    p.add_argument("--k", action=number(float), metavar="K",
                   help="bilateral: sigmoid sharpness in 1/pixel^2; larger finds smaller jumps (default: 2)")
    # default None: a --key given with a .npy NORMALS is refused, not ignored
    p.add_argument("--key", default=None, help=f"variable name in a .mat file (default: {MAT_KEY})")
    p.add_argument("-o", "--output", required=True, metavar="OUTDIR", help="output folder (created)")
    p.add_argument("--mesh-format", default="ply", choices=("ply", "obj", "stl", "glb"), help="mesh file type")
    p.add_argument("--force", action="store_true", help="replace a non-empty OUTDIR")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


MEAN_DEPTH_NEEDS_K = "--mean-depth: sets the depth of a perspective camera; give --K too"


def read_normals_file(path, key: str = MAT_KEY) -> np.ndarray:
    """(H, W, 3) float64 normals from a .npy or .mat file; raises PhotostereoError naming it.

    Integers are refused: a normal's components are fractions in [-1, 1], so an integer
    array is an encoded image (``(n + 1) / 2`` times full scale), whose every vector would
    face the camera.
    """
    from photostereo.io import check_regular_file, read_normals_mat, read_npy

    path = check_regular_file(path, "normals file")
    if path.suffix.lower() == ".mat":
        normals = read_normals_mat(path, key)
    else:
        normals = read_npy(path, "normals file")
    if normals.ndim != 3 or normals.shape[2] != 3 or normals.dtype.kind not in "fiu":
        raise PhotostereoError(f"{path}: expected (H, W, 3) numeric normals, got {_dtype_words(normals.dtype)} "
                               f"of shape {normals.shape}")
    if normals.dtype.kind in "iu":
        raise PhotostereoError(f"{path}: holds integers ({normals.dtype}), not normals, whose components are "
                               "fractions in [-1, 1]: an encoded normal image? Decode it to n = value / full scale "
                               "* 2 - 1 (photostereo.conventions.rgb16_to_normals for 16-bit) and save floats")
    return normals.astype(np.float64)


def _dtype_words(dtype) -> str:
    """``"strings (<U3)"`` style: what a .npy file holds, for messages."""
    kinds = {"U": "strings", "S": "byte strings", "O": "Python objects", "c": "complex numbers", "b": "booleans",
             "V": "records", "M": "dates", "m": "time spans"}
    return f"{kinds.get(dtype.kind, 'numbers')} ({dtype})"


def read_mask_file(path, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool mask from an image (white = object) or a .npy file of that shape.

    A .npy mask holds booleans (reconstruct's valid.npy), or numbers of two values, 0 and
    one other (1, 255): any other array is a map, not a mask (a height.npy, NaN outside, was
    read as a mask of the whole image), and is refused.
    """
    from photostereo.io import read_mask, read_npy

    path = Path(path)
    if path.suffix.lower() != ".npy":
        return read_mask(path, shape)
    mask = read_npy(path, "mask file")
    if mask.shape != tuple(shape):
        raise PhotostereoError(f"{path}: mask shape {mask.shape} differs from the normals' {tuple(shape)}")
    _check_two_valued(path, mask)
    if not mask.any():
        raise PhotostereoError(f"{path}: mask is empty")
    return mask.astype(bool)


def _check_two_valued(path, mask: np.ndarray) -> None:
    """Refuse a .npy mask that is not booleans or numbers of the values 0 and one other."""
    if mask.dtype.kind == "b":
        return
    if mask.dtype.kind not in "fiu":
        raise PhotostereoError(f"{path}: expected a mask of booleans, got {_dtype_words(mask.dtype)}")
    values = np.unique(mask)  # sorted, NaN last
    if values.size > 2 or (values.size == 2 and values[0] != 0) or not np.isfinite(values).all():
        shown = ", ".join(f"{v:g}" for v in values[:3]) + (", ..." if values.size > 3 else "")
        raise PhotostereoError(f"{path}: not a mask: holds {values.size} distinct values ({shown}), a map rather "
                               "than a mask (height.npy, albedo.npy?); a mask .npy holds booleans, or 0 and one "
                               "other value (e.g. 1 or 255)")


def read_camera_matrix(path) -> np.ndarray:
    """(3, 3) float64 from a text file (3 rows of 3 numbers) or a .npy file."""
    from photostereo.io import check_regular_file, read_npy

    path = check_regular_file(path, "camera matrix file")
    if path.suffix.lower() == ".npy":
        K = read_npy(path, "camera matrix file")
    else:
        try:
            K = np.loadtxt(path, ndmin=2, encoding="utf-8-sig")
        except (ValueError, OSError) as exc:
            raise PhotostereoError(f"{path}: cannot read a 3x3 camera matrix ({exc})") from None
    if K.shape != (3, 3) or K.dtype.kind not in "fiu":
        raise PhotostereoError(f"{path}: expected a 3x3 camera matrix of numbers, got {_dtype_words(K.dtype)} "
                               f"of shape {K.shape}")
    return K.astype(np.float64)


def _checked_camera_matrix(path, shape) -> np.ndarray:
    from photostereo.integrate import check_camera_matrix

    K = read_camera_matrix(path)  # its errors name the file already
    try:
        return check_camera_matrix(K, shape)
    except PhotostereoError as exc:
        raise PhotostereoError(f"{path}: {str(exc).removeprefix('K: ')}") from None


def report_frame(pinhole: bool) -> str:
    """report.json's ``frame``, as reconstruct's: the axes and the units of the height and the mesh.

    :data:`photostereo.conventions.FRAME`, and with ``--K`` (``pinhole``) what the height and
    the mesh vertices are then (:func:`photostereo.conventions.pinhole_heights`), whose mean
    depth this report holds as ``mean_depth``.
    """
    from photostereo.conventions import FRAME, pinhole_heights

    return FRAME + (f"; {pinhole_heights('mean_depth')}" if pinhole else "")


def run(args) -> int:
    from photostereo.cli.progress import Progress
    from photostereo.integrate import PERSPECTIVE_METHODS, camera_frame_height, check_mean_depth, integrate
    from photostereo.io import write_json, write_npy
    from photostereo.mesh import export_mesh, height_to_mesh
    from photostereo.outdir import atomic_directory

    progress = Progress(quiet=args.quiet)
    start = time.perf_counter()
    out = Path(args.output)
    if args.K is not None and args.method not in PERSPECTIVE_METHODS:
        raise PhotostereoError(f"--method {args.method}: a perspective camera (--K) is integrated with "
                               f"{' or '.join(PERSPECTIVE_METHODS)} only")
    if args.k is not None and args.method != "bilateral":
        raise PhotostereoError(f"--k: the sharpness of --method bilateral; --method {args.method} has none")
    if args.mean_depth is not None:
        if args.K is None:
            raise PhotostereoError(MEAN_DEPTH_NEEDS_K)
        check_mean_depth(args.mean_depth, "--mean-depth")
    if args.key is not None and Path(args.normals).suffix.lower() != ".mat":
        raise PhotostereoError(f"--key {args.key}: names a variable of a .mat file; {args.normals} is not one")
    with atomic_directory(out, force=args.force, reads=(args.normals, args.mask, args.K)) as tmp:
        with progress.stage("load", f"loading {args.normals}"):
            normals = read_normals_file(args.normals, MAT_KEY if args.key is None else args.key)
            if args.mask is not None:
                mask = read_mask_file(args.mask, normals.shape[:2])
            else:
                mask = np.all(np.isfinite(normals), axis=2) & (np.linalg.norm(np.nan_to_num(normals), axis=2) > 0)
                if not mask.any():
                    raise PhotostereoError(f"{args.normals}: no finite non-zero normal to integrate")
            K = None if args.K is None else _checked_camera_matrix(args.K, mask.shape)
        with progress.stage("integrate", f"integrating {int(mask.sum())} pixels ({args.method})"):
            options = {} if args.k is None else {"k": args.k}
            bar = progress.fraction(f"integration ({args.method})")
            if K is None:
                height, result = integrate(normals, mask, method=args.method, progress=bar, **options)
                points = None
            else:
                options["mean_depth"] = args.mean_depth
                depth, result = integrate(normals, mask, method=args.method, K=K, progress=bar, **options)
                points, height, result = camera_frame_height(depth, K, result)
        warn_integration_unconverged(result, args.method, command="integrate")
        warn_integration_parts(result, args.method, command="integrate")
        with progress.stage("mesh", "meshing"):
            try:
                mesh, mesh_skipped = height_to_mesh(height, mask, points=points), None
            except PhotostereoError as exc:  # a mask too thin to triangulate: keep the height
                mesh, mesh_skipped = None, str(exc)
        if mesh_skipped:
            warnings.warn(f"no mesh: {mesh_skipped}; the other outputs are written", PhotostereoWarning)
        with progress.stage("write", f"writing {out}"):
            write_npy(tmp / "height.npy", height.astype(np.float32))
            if K is not None:
                write_npy(tmp / "depth.npy", depth)
            if result.weights is not None:
                write_npy(tmp / "weights.npy", np.stack([result.weights[s] for s in ("x+", "x-", "y+", "y-")]))
            if mesh is not None:
                export_mesh(mesh, tmp / f"mesh.{args.mesh_format}")
            write_json(tmp / "report.json", {
                "normals": str(args.normals),
                "mask": None if args.mask is None else str(args.mask),
                "method": result.method,
                "frame": report_frame(K is not None),
                "options": {key: value for key, value in options.items() if value is not None},
                "K": None if K is None else K.tolist(),
                "pixels": int(mask.sum()),
                "facing_away": result.facing_away,
                "components": result.components,
                "component_pixels": result.component_pixels,
                "height_range": result.height_range,
                **({"mean_depth": result.extras["mean_depth"], "depth_range": result.extras["depth_range"]}
                   if K is not None else {}),
                "iterations": result.iterations,
                "converged": result.converged,
                "residual": result.residual,
                "tolerance": result.tolerance,
                **({"mesh_skipped": mesh_skipped} if mesh_skipped else {}),
                "seconds": {**progress.timings, "total": time.perf_counter() - start},
                "files": {name: OUTPUT_FILES.get(name, OUTPUT_FILES["mesh.ply"])
                          for name in sorted([path.name for path in tmp.iterdir()] + ["report.json"])},
            })
    if result.facing_away:
        warnings.warn(f"{args.normals}: {result.facing_away} of {int(mask.sum())} pixels left out, their normals "
                      "face away from the camera (n_z <= 0); their height is NaN", PhotostereoWarning)
    progress.say(f"{result.method}: {result.iterations} iterations, residual {result.residual:.3g}, "
                 f"{result.seconds:.2f} s")
    return 0
