"""``photostereo reconstruct STACK -o OUTDIR``: the main job (the OUTDIR layout is :mod:`photostereo.output`)."""

from __future__ import annotations

import time
import warnings
from contextlib import ExitStack
from pathlib import Path

from photostereo.cli.main import SUBCOMMANDS
from photostereo.cli.numbers import number
from photostereo.cli.progress import (Progress, warn_integration_parts, warn_integration_unconverged,
                                      warn_mirrored_truth, warn_unconverged)


def add_stack_arguments(parser) -> None:
    """The options that say how to read a stack (shared with `compare`)."""
    parser.add_argument("stack", metavar="STACK",
                        help="a DiLiGenT-layout folder, a UW listing (<object>.txt), or a folder of images with a lights file")
    parser.add_argument("--lights", metavar="PATH",
                        help="light directions file, or a calibration folder from `photostereo calibrate`")
    parser.add_argument("--intensities", metavar="FILE", help="per-light (and per-channel) intensities file")
    parser.add_argument("--mask", metavar="FILE", help="mask image (white = object)")
    parser.add_argument("--srgb", action="store_true", help="linearise sRGB-encoded 8- or 16-bit images")
    parser.add_argument("--white-level", action=number(float), metavar="N", default=None,
                        help="raw value at which the sensor clips, e.g. 15359 for 14-bit data after a black level "
                             "of 1024 (default: 65535, or the full scale of a 10-16 bit sensor the 16-bit values "
                             "top out at)")


def register(subparsers) -> None:
    from photostereo.estimate import MODELS
    from photostereo.tiles import default_memory_budget, format_bytes

    p = subparsers.add_parser("reconstruct", help=SUBCOMMANDS["reconstruct"],
                              description="Reconstruct normals, albedo (roughness), a height map and a mesh.")
    add_stack_arguments(p)
    p.add_argument("-o", "--output", required=True, metavar="OUTDIR", help="output folder (created)")
    p.add_argument("--model", default="auto", choices=MODELS,
                   help="reflectance model; 'auto' decides from the data whether a roughness term is needed and "
                        "at which granularity (none, scene, region, pixel), a named model overrides it "
                        "(default: %(default)s)")
    p.add_argument("--integrator", default="lsq", choices=("lsq", "dct", "fc", "bilateral"),
                   help="normal integration method (default: %(default)s)")
    p.add_argument("--K", metavar="FILE",
                   help="3x3 camera matrix (OpenCV layout, text or .npy) for a perspective camera: depth by "
                        "integrating log-depth (--integrator lsq or bilateral), mesh vertices back-projected")
    p.add_argument("--mean-depth", action=number(float), metavar="D",
                   help="with --K: the mean depth over the mask, which the normals cannot tell (default: fx)")
    p.add_argument("--roughness-mode", choices=("scene", "pixel"),
                   help="rough models: one roughness for the scene or one per pixel (default: scene; auto "
                        "chooses its own)")
    p.add_argument("--roughness-evidence", choices=("required", "ignored"),
                   help="rough models with one roughness for the scene: keep the fitted roughness only where "
                        "the data are evidence of it by auto's rules, else fit at roughness 0 and say why in "
                        "report.json (required, the default), or keep it always (ignored)")
    p.add_argument("--max-iter", action=number(int), metavar="N",
                   help="iteration limit of the rough solvers, auto's and a robust --loss's")
    p.add_argument("--trim", nargs="?", const="0.1,0.5", metavar="DARK,BRIGHT",
                   help="fit each pixel without the darkest and brightest fractions of its observations "
                        "(highlights, cast shadows); alone: 0.1,0.5, chosen leave-one-object-out on the "
                        "DiLiGenT crops (BENCHMARKS.md); it helps shiny objects and hurts matte ones")
    p.add_argument("--loss", default="l2", choices=("l2", "cauchy", "tukey"),
                   help="fitted models: least squares, or a robust loss by iteratively reweighted least "
                        "squares with the residuals in units of the stack's noise (default: %(default)s)")
    p.add_argument("--shape-aware", nargs="?", const="shadows+interreflections", default="auto",
                   choices=("auto", "off", "shadows", "shadows+interreflections"),
                   help="after the first estimate, integrate and estimate again (up to 3 times) without the "
                        "observations the recovered shape shadows itself and (alone: also) less the light it "
                        "reflects onto itself, for concave objects; orthographic and in-memory only; auto "
                        "does so where the recovered shape reflects at least 3%% of the light onto itself and "
                        "the images confirm it, where the passes can run (in memory, orthographic, not the "
                        "'lambertian' baseline) (default: %(default)s)")
    p.add_argument("--refine-intensities", action="store_true",
                   help="fit a scale per light from the object itself (jointly with its normals, the scale "
                        "combinations the images cannot tell held) and divide it out before the model fits; "
                        "report.json records the scales and whether they were applied; in-memory only")
    p.add_argument("--mesh-format", default="ply", choices=("ply", "obj", "stl", "glb"), help="mesh file type")
    p.add_argument("--memory", metavar="SIZE",
                   help="peak memory of the estimation, e.g. 8G; a stack that does not fit is kept on disk "
                        f"and estimated in bands of rows (default: half the machine's memory, {format_bytes(default_memory_budget())})")
    p.add_argument("--tile-rows", action=number(int), metavar="N",
                   help="keep the images on disk and estimate in bands of N rows (default: chosen from --memory)")
    p.add_argument("--cache-dir", metavar="DIR",
                   help="where the on-disk image cache of the banded estimation goes (default: inside the "
                        "temporary output folder); with --dask the workers must see it")
    p.add_argument("--dask", metavar="ADDRESS",
                   help="run the banded estimation on a Dask cluster (scheduler address, e.g. tcp://host:8786; "
                        "needs photostereo[dask])")
    p.add_argument("--force", action="store_true", help="replace a non-empty OUTDIR")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


def stack_inputs(args, files) -> list:
    """Every file and folder a run on this stack reads (OUTDIR may neither be nor contain one), the
    camera matrix of ``reconstruct --K`` included (``compare`` has none)."""
    return [args.stack, args.lights, args.intensities, args.mask, getattr(args, "K", None), *files.image_paths,
            files.mask_path, files.normals_gt_path, files.source.get("light_directions"),
            files.source.get("light_intensities")]


def load_described(files, args, progress: Progress):
    """Decode a stack's images as one timed stage and describe the stack."""
    from photostereo.io import load_files

    with progress.stage("load", f"loading {args.stack}"):
        stack = load_files(files)
    _describe(stack, progress)
    return stack


def _describe(stack, progress: Progress) -> None:
    progress.say(f"{stack.num_lights} lights, {stack.shape[1]}x{stack.shape[0]} px, "
                 f"{int(stack.mask.sum())} in the mask, {stack.bit_depth}-bit, {stack.num_channels} channel(s)")
    pairing = stack.source.get("pairing", {})
    for i, (name, (x, y, z)) in enumerate(pairing.get("first", []) + pairing.get("last", [])):
        if pairing.get("last") and i == len(pairing["first"]):
            progress.say("  ...")
        progress.say(f"  {name} <- light ({x:+.3f}, {y:+.3f}, {z:+.3f})")


INTEGRATION_BYTES_PER_PIXEL = {"lsq": 550, "bilateral": 950, "dct": 200, "fc": 200}
"""Peak bytes per mask pixel of each integrator, rounded up from measurements at 3 Mpx
(lsq 520, bilateral 914, dct 179) and 12 Mpx (lsq about 450, benchmarks/bench_memory.py)."""


def warn_integration_memory(mask_pixels: int, integrator: str, budget: int) -> None:
    """Warn before the work when the integrator alone would need more than the memory budget."""
    from photostereo.errors import PhotostereoWarning
    from photostereo.tiles import format_bytes

    need = INTEGRATION_BYTES_PER_PIXEL.get(integrator, 0) * mask_pixels
    if need > budget:
        lighter = min(INTEGRATION_BYTES_PER_PIXEL, key=INTEGRATION_BYTES_PER_PIXEL.get)
        warnings.warn(f"--integrator {integrator}: {mask_pixels} pixels need about {format_bytes(need)}, more than "
                      f"the {format_bytes(budget)} of --memory (--integrator {lighter} needs about "
                      f"{format_bytes(INTEGRATION_BYTES_PER_PIXEL[lighter] * mask_pixels)})", PhotostereoWarning)


def parse_trim(text: str) -> tuple[float, float]:
    """``--trim DARK,BRIGHT`` as two checked fractions."""
    from photostereo.cli.numbers import plain_number
    from photostereo.errors import PhotostereoError
    from photostereo.estimate.observations import check_trim

    try:
        values = [plain_number(v, "--trim") for v in text.split(",")]
    except PhotostereoError as exc:
        raise PhotostereoError(f"--trim: expected DARK,BRIGHT fractions such as 0.1,0.5, got {text!r} "
                               f"({str(exc).removeprefix('--trim: ')})") from None
    if len(values) != 2:
        raise PhotostereoError(f"--trim: expected two fractions DARK,BRIGHT, got {text!r}")
    try:
        return check_trim(values)
    except PhotostereoError as exc:
        raise PhotostereoError(f"--{exc}") from None


def _passes_asked_for(args) -> bool:
    """``--shape-aware`` names passes to run (not ``off``, nor ``auto``, which runs none where
    they are impossible)."""
    return args.shape_aware not in ("auto", "off")


def shape_aware_for(args) -> str | None:
    """``--shape-aware`` as :func:`photostereo.pipeline.reconstruct` takes it (``off`` is None), banded or not."""
    return None if args.shape_aware == "off" else args.shape_aware


def _check_model_options(args) -> None:
    """Refuse ``--roughness-mode``, ``--roughness-evidence`` and ``--max-iter`` where the model would ignore them."""
    from photostereo.estimate import check_model_options

    evidence = None if args.roughness_evidence is None else args.roughness_evidence == "required"
    check_model_options(args.model, roughness_mode=args.roughness_mode, roughness_evidence=evidence,
                        max_iter=args.max_iter, loss=args.loss, flags=True)


def _check_options(args) -> int:
    """Validate the numeric options; returns the memory budget in bytes."""
    from photostereo.cli.integrate import MEAN_DEPTH_NEEDS_K
    from photostereo.errors import PhotostereoError
    from photostereo.integrate import check_mean_depth
    from photostereo.tiles import default_memory_budget, parse_memory

    for name in ("max_iter", "tile_rows"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise PhotostereoError(f"--{name.replace('_', '-')}: must be at least 1, got {value}")
    if args.cache_dir is not None and not Path(args.cache_dir).is_dir():
        raise PhotostereoError(f"{args.cache_dir}: --cache-dir is not a folder")
    if args.cache_dir is not None:
        import os

        cache, out = Path(os.path.realpath(args.cache_dir)), Path(os.path.realpath(args.output))
        # The OUTDIR is moved into place, or replaced whole by --force, only if unchanged since the start.
        if cache == out or out in cache.parents:
            where = "is" if cache == out else "is inside"
            raise PhotostereoError(f"{args.cache_dir}: --cache-dir {where} the OUTDIR {args.output}, which the run "
                                   "replaces whole; put the image cache elsewhere, or leave --cache-dir out (the "
                                   "default is the run's temporary folder)")
    explicit_shape_aware = _passes_asked_for(args)
    if explicit_shape_aware and args.model == "lambertian":
        raise PhotostereoError("--shape-aware: the official 'lambertian' baseline uses every observation; "
                               "use --model lambertian-robust or another model")
    if explicit_shape_aware and args.K is not None:
        raise PhotostereoError("--shape-aware: needs an orthographic height field; leave --K out")
    if args.trim is not None:
        args.trim = parse_trim(args.trim)
        if args.model == "lambertian":
            raise PhotostereoError("--trim: the official 'lambertian' baseline uses every observation; "
                                   "use --model lambertian-robust or another model")
    if args.loss != "l2" and args.model in ("lambertian", "auto"):
        raise PhotostereoError(f"--loss: {args.loss!r} is for the fitted models, not --model {args.model} "
                               "(use --model lambertian-robust or a rough model)")
    from photostereo.estimate.specular import SPECULAR_MODELS

    if args.loss != "l2" and args.model in SPECULAR_MODELS:  # the fit refuses it too, after the images are read
        raise PhotostereoError(f"--loss: --model {args.model} fits with its own Cauchy loss (leave --loss out)")
    _check_model_options(args)
    if args.K is None and args.mean_depth is not None:
        raise PhotostereoError(MEAN_DEPTH_NEEDS_K)
    if args.mean_depth is not None:
        check_mean_depth(args.mean_depth, "--mean-depth")
    return parse_memory(args.memory) if args.memory is not None else default_memory_budget()


def integrate_options_for(args, shape: tuple[int, int], progress: Progress) -> dict:
    """The integrator's options: its progress bar, and ``--K`` and ``--mean-depth``."""
    from photostereo.cli.integrate import _checked_camera_matrix
    from photostereo.errors import PhotostereoError
    from photostereo.integrate import PERSPECTIVE_METHODS

    options = {"progress": progress.fraction(f"integration ({args.integrator})")}
    if args.K is None:
        return options
    if args.integrator not in PERSPECTIVE_METHODS:
        raise PhotostereoError(f"--integrator {args.integrator}: a perspective camera (--K) is integrated with "
                               f"{' or '.join(PERSPECTIVE_METHODS)} only")
    return {**options, "K": _checked_camera_matrix(args.K, shape), "mean_depth": args.mean_depth}


def plan_rows_for(args, files, first, budget: int) -> int | None:
    """Rows per band for the banded path, or None when the whole stack fits in ``budget``."""
    from photostereo.tiles import in_memory_bytes, plan_rows

    h, w, c = first.shape
    k, itemsize = files.num_lights, first.dtype.itemsize
    with_truth = files.normals_gt_path is not None
    if args.tile_rows is not None:
        rows = min(args.tile_rows, h)
        if args.memory is not None:
            _warn_rows_beyond_memory(rows, (h, w), k, c, itemsize, args.model, budget, with_truth)
        return rows
    if args.dask is None and in_memory_bytes(k, (h, w), c, itemsize, h * w, args.model) <= budget:
        return None
    return plan_rows((h, w), k, c, itemsize, args.model, budget, with_truth=with_truth)


def _warn_rows_beyond_memory(rows: int, shape, k: int, c: int, itemsize: int, model: str, budget: int,
                             with_truth: bool) -> None:
    """Warn where ``--tile-rows``, which sets the bands, asks for more than the ``--memory`` also given."""
    from photostereo.errors import PhotostereoError, PhotostereoWarning
    from photostereo.tiles import band_plan_bytes, format_bytes, plan_rows

    need = band_plan_bytes(shape, k, c, itemsize, model, rows, with_truth)
    if need <= budget:
        return
    try:
        fits = f"--tile-rows {plan_rows(shape, k, c, itemsize, model, budget, with_truth=with_truth)} fits"
    except PhotostereoError:
        fits = "not one row fits"
    warnings.warn(f"--tile-rows {rows}: bands of {rows} rows need about {format_bytes(need)}, more than the "
                  f"{format_bytes(budget)} of --memory ({fits})", PhotostereoWarning)


def run(args) -> int:
    from photostereo.errors import PhotostereoError
    from photostereo.io import find_stack_files, read_image
    from photostereo.outdir import atomic_directory
    from photostereo.pipeline import reconstruct

    budget = _check_options(args)
    out = Path(args.output)
    progress = Progress(quiet=args.quiet)
    start = time.perf_counter()
    files = find_stack_files(args.stack, lights=args.lights, intensities=args.intensities, mask=args.mask,
                             srgb=args.srgb, white_level=args.white_level)
    with ExitStack() as context:
        client = None
        if args.dask is not None:
            from photostereo.distributed import connect

            client = context.enter_context(connect(args.dask))
        # The temporary folder beside OUTDIR is made before any image is decoded: a
        # folder that cannot be written fails before the work, and an interruption removes it.
        tmp = context.enter_context(atomic_directory(out, force=args.force, reads=stack_inputs(args, files)))
        rows = plan_rows_for(args, files, read_image(files.image_paths[0]), budget)
        if rows is not None and args.model != "auto":  # before the images are decoded into the cache
            from photostereo.tiles import check_tiled_model

            check_tiled_model(args.model)
        options = {"roughness_mode": args.roughness_mode or "scene", "max_iter": args.max_iter}
        if args.trim is not None:
            if rows is not None:
                raise PhotostereoError("--trim: not available when the stack is estimated in bands (--memory, "
                                       "--tile-rows, --dask); give more --memory or leave --trim out")
            options["trim"] = args.trim
        if args.loss != "l2":
            if rows is not None:
                raise PhotostereoError("--loss: not available when the stack is estimated in bands (--memory, "
                                       "--tile-rows, --dask); give more --memory or leave --loss out")
            options["loss"] = args.loss
        if args.roughness_evidence is not None:
            options["roughness_evidence"] = args.roughness_evidence == "required"
        if args.refine_intensities and rows is not None:
            raise PhotostereoError("--refine-intensities: not available when the stack is estimated in bands "
                                   "(--memory, --tile-rows, --dask); give more --memory or leave it out")
        if _passes_asked_for(args) and rows is not None:
            raise PhotostereoError("--shape-aware: not available when the stack is estimated in bands (--memory, "
                                   "--tile-rows, --dask); give more --memory or leave --shape-aware out")
        if rows is None:
            from photostereo.estimate import AUTO, ROUGH_MODELS

            if args.model in ROUGH_MODELS + (AUTO,):
                options["progress"] = progress.fraction("pixels fitted")
            if args.model == AUTO:
                options["decision_progress"] = progress.fraction("model decision")
            stack = load_described(files, args, progress)
            warn_integration_memory(int(stack.mask.sum()), args.integrator, budget)
            result = reconstruct(stack, args.model, args.integrator, progress=progress,
                                 shape_aware=shape_aware_for(args),
                                 refine_intensities=args.refine_intensities, estimate_options=options,
                                 integrate_options=integrate_options_for(args, stack.shape, progress))
        else:
            stack, result = _reconstruct_in_bands(args, files, rows, options, client, progress,
                                                  Path(args.cache_dir) if args.cache_dir else tmp, budget)
        if "selection" in result.estimate.info:
            progress.say(result.estimate.info["selection"]["summary"])
        if "roughness_evidence" in result.estimate.info:
            progress.say(result.estimate.info["roughness_evidence"]["summary"])
        warn_unconverged(result.estimate)
        warn_integration_unconverged(result.integration, args.integrator)
        warn_integration_parts(result.integration, args.integrator)
        warn_mirrored_truth(stack, result.estimate.normals)
        if result.mesh_skipped:
            from photostereo.errors import PhotostereoWarning

            warnings.warn(f"no mesh: {result.mesh_skipped}; the other outputs are written", PhotostereoWarning)
        with progress.stage("write", f"writing {out}"):
            write_outputs(tmp, result, args, progress.timings, time.perf_counter() - start,
                          {"memory_budget": budget, "tile_rows": rows}, progress.fraction("files written"))
    if result.error_stats is not None:
        from photostereo.evaluate import missing_normals

        s, missing = result.error_stats, missing_normals(result.estimate.normals, stack.mask)
        without = f" ({missing} pixels without a normal, scored 90 deg)" if missing else ""
        progress.say(f"angular error: mean {s['mean']:.2f} deg, median {s['median']:.2f} deg{without}")
    return 0


def _reconstruct_in_bands(args, files, rows: int, options: dict, client, progress: Progress, cache_root: Path,
                          budget: int):
    """Decode the images into an on-disk cache, estimate band by band (locally or on Dask), integrate."""
    import functools

    from photostereo.outdir import cache_folder
    from photostereo.pipeline import reconstruct
    from photostereo.tiles import estimate_in_tiles, format_bytes, open_lazy_stack

    with cache_folder(cache_root) as cache:
        with progress.stage("load", f"decoding {args.stack} into an image cache"):
            stack = open_lazy_stack(files, cache, progress=progress.fraction("images decoded"))
        _describe(stack, progress)
        warn_integration_memory(int(stack.mask.sum()), args.integrator, budget)
        where = f"on Dask at {args.dask}" if client is not None else "locally"
        progress.say(f"estimating in bands of {rows} rows {where} (image cache "
                     f"{format_bytes(stack.cache.nbytes)} in {cache_root})")
        bands = {**options, "rows": rows, "progress": progress.fraction("bands")}
        if client is not None:
            from photostereo.distributed import estimate_on_dask

            estimator = functools.partial(estimate_on_dask, client=client)
        else:
            estimator = estimate_in_tiles
        result = reconstruct(stack, args.model, args.integrator, estimate_options=bands, progress=progress,
                             estimator=estimator, shape_aware=shape_aware_for(args),
                             integrate_options=integrate_options_for(args, stack.shape, progress))
    return stack, result


def write_outputs(folder: Path, result, args, timings: dict, seconds: float, plan: dict | None = None,
                  progress=None) -> None:
    """Write the output files into ``folder`` (:func:`photostereo.output.write_outputs`), with the CLI's options
    in the report; ``progress(done, total)`` after each file."""
    from photostereo import output

    output.write_outputs(folder, result, mesh_format=args.mesh_format,
                         parameters={"srgb": args.srgb, "dask": args.dask, "trim": args.trim, "loss": args.loss,
                                     "shape_aware": args.shape_aware,
                                     "refine_intensities": args.refine_intensities,
                                     **(plan or {})},
                         timings=timings, seconds=seconds, invocation=invocation(args), progress=progress)


def invocation(args) -> dict:
    """The command line as run, the working folder, and every input path made absolute."""
    import os

    inputs = {name: os.path.abspath(getattr(args, name)) for name in ("stack", "lights", "intensities", "mask", "K")
              if getattr(args, name, None) is not None}
    return {"command_line": getattr(args, "command_line", None), "cwd": os.getcwd(), "inputs": inputs}
