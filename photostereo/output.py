"""A reconstruction's files: what ``photostereo reconstruct`` writes, and :func:`save` for the API.

The CLI and :func:`save` write through :func:`write_outputs`, so a notebook and the
command line produce the same folder: arrays as ``.npy``, 16-bit PNG previews, the
mesh and ``report.json`` (see the README's table).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from photostereo.conventions import check_option, check_path, check_type

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["stack_summary", "write_outputs", "save"]


OUTPUT_FILES = {
    "normals.npy": "(H, W, 3) float32 unit normals, camera frame (x right, y up, z to camera), NaN outside",
    "normals.png": "16-bit RGB, n * 0.5 + 0.5",
    "albedo.npy": "(H, W, C) float32 per-channel albedo, NaN outside",
    "albedo.png": "16-bit, albedo scaled by its 99.5th percentile",
    "height.npy": "(H, W) float32 height in pixel units along +z (camera frame z with --K), NaN outside",
    "height.png": "the height map in false colour with its scale (pixels)",
    "valid.npy": "(H, W) bool, pixels whose normal could be estimated",
    "mesh.ply": "binary PLY, albedo as vertex colours",
    "report.json": "model, parameters, timings, counts, errors",
}
"""The files every reconstruction folder holds, and what each is (listed in ``report.json``)."""

OPTIONAL_FILES = {
    "residual.npy": "(H, W) float32 RMS residual of the fit over the observations used, NaN outside",
    "roughness.npy": "(H, W) float32 fitted roughness (unit in estimation.roughness_unit), NaN outside",
    "roughness.png": "the roughness map in false colour with its scale",
    "uncertainty.npy": "(H, W) float32 normal uncertainty in degrees, NaN outside",
    "specular.npy": "(H, W, J) float32 weights of the J specular lobes of the diffuse + specular models "
                    "(their GGX widths in estimation.specular.lobe_alphas), NaN outside",
    "error.npy": "(H, W) float32 angular error in degrees against the ground truth, NaN outside",
    "error.png": "the angular-error map in false colour with its scale (degrees)",
}
"""Files written only when the model or the stack has them (rough models, ground truth)."""

LAMBERTIAN = ("lambertian", "lambertian-robust")


def observation_counts(stack) -> dict:
    """Saturated and dark observations inside the mask (kept by a LazyStack, counted on an ImageStack)."""
    counts = getattr(stack, "counts", None)
    if counts is not None:
        return dict(counts)
    return {"saturated_observations": int(stack.saturated[:, stack.mask].sum()),
            "dark_observations": int(stack.dark[:, stack.mask].sum())}


def stack_summary(stack) -> dict:
    """The ``"stack"`` section of ``report.json``: source, size, bit depth, mask pixels, counts.

    Parameters
    ----------
    stack : ImageStack or photostereo.tiles.LazyStack

    Returns
    -------
    summary : dict
        ``stack.source`` (with ``images`` replaced by their number), ``lights``,
        ``height``, ``width``, ``channels``, ``bit_depth``, ``mask_pixels``,
        ``saturated_observations`` and ``dark_observations``.

    References
    ----------
    .. [1] The OUTDIR layout of the README, section "What OUTDIR holds".

    Examples
    --------
    >>> from photostereo import synthetic
    >>> stack = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, polar_deg=45.0)).to_stack()
    >>> from photostereo.output import stack_summary
    >>> summary = stack_summary(stack)
    >>> summary["lights"], summary["height"], summary["width"], summary["bit_depth"], summary["mask_pixels"]
    (8, 24, 24, 16, 368)
    """
    return {**stack.source, "images": len(stack.source.get("images", [])),
            "lights": stack.num_lights, "height": stack.shape[0], "width": stack.shape[1],
            "channels": stack.num_channels, "bit_depth": stack.bit_depth,
            "mask_pixels": int(stack.mask.sum()), **observation_counts(stack)}


def _jsonable(value):
    """The report's values as JSON: dataclasses as dicts, arrays of more than 16 values and
    callables left out, the rest as :func:`photostereo.io.write_json` writes it."""
    from photostereo.io import finite_json

    if dataclasses.is_dataclass(value):
        value = {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()
                if not (isinstance(v, np.ndarray) and v.size > 16) and not callable(v)}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return finite_json(value)  # NumPy values unwrapped, NaN and infinities as None


def describe_file(name: str) -> str:
    """What a file of a reconstruction folder holds (:data:`OUTPUT_FILES`, :data:`OPTIONAL_FILES`)."""
    if name.startswith("mesh."):
        return OUTPUT_FILES["mesh.ply"].replace("binary PLY", name.removeprefix("mesh.").upper())
    return {**OUTPUT_FILES, **OPTIONAL_FILES}.get(name, "")


def build_report(result, *, command: str = "reconstruct", parameters: dict | None = None,
                 timings: dict | None = None, seconds: float | None = None, written: list | None = None,
                 invocation: dict | None = None) -> dict:
    """The ``report.json`` contents of a :class:`~photostereo.pipeline.Reconstruction`.

    Parameters
    ----------
    result : Reconstruction
    command : str
        What made it (``"reconstruct"`` for the CLI).
    parameters : dict, optional
        Further parameters to record beside the estimation options (e.g. the CLI's
        ``srgb``, ``dask`` and memory plan).
    timings : dict, optional
        Seconds per stage; default ``result.timings``.
    seconds : float, optional
        Total wall time; default the sum of the stages.
    written : list of str, optional
        The files of the folder, for ``outputs``; default the files every folder has.
    invocation : dict, optional
        How it was run (the CLI's command line, working folder and absolute input paths).

    Returns
    -------
    report : dict
        JSON-ready: arrays of more than 16 values and callables are left out,
        non-finite floats become None.
    """
    from photostereo import __version__, conventions

    est = result.estimate
    options = result.estimate_options
    timings = dict(result.timings if timings is None else timings)
    mask_pixels = result.stack_info.get("mask_pixels", int(est.valid.sum()))
    return _jsonable({
        "photostereo": __version__,
        "command": command,
        **({"invocation": invocation} if invocation else {}),
        "model": result.model,
        "integrator": result.integrator,
        "parameters": {**estimation_parameters(result.model, options), **(parameters or {})},
        "frame": conventions.FRAME + (f"; {conventions.PINHOLE_HEIGHTS}" if _pinhole(result) else ""),
        "stack": result.stack_info,
        "pixels": {"mask": mask_pixels, "valid": int(est.valid.sum()),
                   "invalid": mask_pixels - int(est.valid.sum()),
                   "invalid_reasons": est.info.get("invalid_reasons")},
        "estimation": est.info,
        "integration": result.integration,
        "timings_s": {**timings, "total": sum(timings.values()) if seconds is None else seconds},
        "errors_deg": result.error_stats,
        **({"mesh_skipped": result.mesh_skipped} if getattr(result, "mesh_skipped", None) else {}),
        "outputs": {name: describe_file(name) for name in written} if written is not None else OUTPUT_FILES,
    })


def estimation_parameters(model: str, options: dict) -> dict:
    """The estimation options of ``report.json`` as ``model`` took them.

    ``roughness_mode`` only for the rough models (auto chooses its own: the estimation's
    ``roughness_mode``), ``roughness_evidence`` (default True) only where one roughness for
    the scene is judged, ``max_iter`` (default
    :data:`~photostereo.estimate.oren_nayar.MAX_ITER`) only where a solver iterates: None
    where the model ignores the option. The other options as given.

    Parameters
    ----------
    model : str
        As requested (``"auto"`` included).
    options : dict
        The keyword arguments given to the estimation.

    Returns
    -------
    parameters : dict

    Examples
    --------
    >>> from photostereo.output import estimation_parameters
    >>> estimation_parameters("lambertian-robust", {"roughness_mode": "scene"})
    {'roughness_mode': None, 'max_iter': None, 'roughness_evidence': None}
    >>> estimation_parameters("oren-nayar", {})
    {'roughness_mode': 'scene', 'max_iter': 50, 'roughness_evidence': True}
    """
    from photostereo.estimate import options_used
    from photostereo.estimate.oren_nayar import MAX_ITER

    used = options_used(model, options.get("roughness_mode", "scene"), options.get("loss", "l2"))
    taken = {"roughness_mode": options.get("roughness_mode", "scene") if used["roughness_mode"] else None,
             "max_iter": (options.get("max_iter") or MAX_ITER) if used["max_iter"] else None,
             "roughness_evidence": bool(options.get("roughness_evidence", True)) if used["roughness_evidence"]
             else None}
    return {**taken, **{name: value for name, value in options.items() if name not in taken}}


def write_outputs(folder, result, *, mesh_format: str = "ply", command: str = "reconstruct",
                  parameters: dict | None = None, timings: dict | None = None, seconds: float | None = None,
                  invocation: dict | None = None, progress=None) -> None:
    """Write every output file of a reconstruction into an existing ``folder``.

    Parameters
    ----------
    folder : Path
        Where the files go (the CLI's and :func:`save`'s temporary folder).
    result : Reconstruction
    mesh_format : {"ply", "obj", "stl", "glb"}
        The mesh file is ``mesh.<mesh_format>``; no mesh file when ``result.mesh`` is None.
    command, parameters, timings, seconds, invocation
        For ``report.json`` (:func:`build_report`).
    progress : callable, optional
        ``progress(done, total)`` after each file written, ``total`` the number of
        files (``report.json``, the last, included).

    References
    ----------
    .. [1] The OUTDIR layout of the README, section "What OUTDIR holds".

    Examples
    --------
    >>> from photostereo import synthetic
    >>> stack = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, polar_deg=45.0)).to_stack()
    >>> import tempfile
    >>> from pathlib import Path
    >>> from photostereo.output import write_outputs
    >>> from photostereo.pipeline import reconstruct
    >>> result = reconstruct(stack, "lambertian-robust")
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     calls = []
    ...     write_outputs(folder, result, progress=lambda done, total: calls.append((done, total)))
    ...     names = sorted(p.name for p in Path(folder).iterdir())
    >>> names[:5], calls[-1] == (len(names), len(names)), len(calls) == len(names)
    (['albedo.npy', 'albedo.png', 'error.npy', 'error.png', 'height.npy'], True, True)
    """
    from photostereo.io import write_json

    folder = Path(folder)
    writers = _file_writers(folder, result, mesh_format)
    total = len(writers) + 1
    for done, write in enumerate(writers, 1):
        write()
        if progress is not None:
            progress(done, total)
    written = sorted(p.name for p in folder.iterdir()) + ["report.json"]
    write_json(folder / "report.json", build_report(result, command=command, parameters=parameters,
                                                    timings=timings, seconds=seconds, written=written,
                                                    invocation=invocation))
    if progress is not None:
        progress(total, total)


def _pinhole(result) -> bool:
    """Whether the reconstruction's height was integrated under a pinhole camera (with K)."""
    return str(getattr(result.integration, "method", "")).startswith("perspective")


def height_label(result) -> str:
    """The colour bar's label of ``height.png``: pixels, or with a camera matrix the units of its mean depth."""
    if not _pinhole(result):
        return "height (px, +z toward the camera)"
    return f"camera-frame z (units of the mean depth {result.integration.extras['mean_depth']:g}; the camera at 0)"


def _file_writers(folder: Path, result, mesh_format: str) -> list:
    """One callable per output file of :func:`write_outputs` other than ``report.json``, each writing its file."""
    from photostereo.conventions import normals_to_rgb16
    from photostereo.figures import plot_error_maps, plot_maps
    from photostereo.io import write_image, write_npy
    from photostereo.mesh import export_mesh
    from photostereo.pipeline import albedo_colours

    est = result.estimate
    chosen = est.info.get("model", result.model)

    def albedo_png():
        albedo16 = np.round(albedo_colours(est.albedo) * 65535).astype(np.uint16)
        write_image(folder / "albedo.png", albedo16 if albedo16.shape[2] == 3 else albedo16[:, :, 0])

    writers = [
        lambda: write_npy(folder / "normals.npy", est.normals),
        lambda: write_image(folder / "normals.png", normals_to_rgb16(est.normals)),
        lambda: write_npy(folder / "albedo.npy", est.albedo),
        albedo_png,
        lambda: write_npy(folder / "height.npy", result.height.astype(np.float32)),
        lambda: write_npy(folder / "valid.npy", est.valid),
    ]
    for name in ("roughness", "residual", "uncertainty", "specular"):
        values = getattr(est, name)
        if values is not None and (name != "roughness" or result.model not in LAMBERTIAN):
            writers.append(lambda name=name, values=values: write_npy(folder / f"{name}.npy", values))
    writers.append(lambda: plot_maps({"height": result.height}, folder / "height.png", height_label(result),
                                     "Height", cmap="viridis"))
    if est.roughness is not None and result.model not in LAMBERTIAN:
        unit = est.info.get("roughness_unit")
        label = "Oren-Nayar sigma (rad)" if unit == "sigma_rad" else "roughness r (0 to 1)"
        writers.append(lambda: plot_maps({chosen: est.roughness}, folder / "roughness.png", label,
                                         "Fitted roughness", floor=0.0))
    if result.error is not None:
        stats = result.error_stats
        writers.append(lambda: write_npy(folder / "error.npy", result.error.astype(np.float32)))
        writers.append(lambda: plot_error_maps({chosen: result.error}, folder / "error.png",
                                               stats={chosen: stats} if stats else None))
    if result.mesh is not None:
        writers.append(lambda: export_mesh(result.mesh, folder / f"mesh.{mesh_format}"))
    return writers


def save(reconstruction, outdir, *, force: bool = False, mesh_format: str = "ply") -> Path:
    """Write a reconstruction to a folder, as ``photostereo reconstruct`` does.

    The files (normals, albedo, height, validity, residual and the rough models'
    maps as ``.npy``; 16-bit PNG previews; the mesh; ``report.json``) are written
    into a temporary folder beside ``outdir``, which is moved into place only when
    complete (:func:`photostereo.io.atomic_directory`): an error or Ctrl-C leaves
    nothing half-written.

    Parameters
    ----------
    reconstruction : Reconstruction
        From :func:`photostereo.reconstruct`.
    outdir : str or os.PathLike
        The folder to create.
    force : bool
        Replace a non-empty ``outdir`` (only once the new one is complete). An
        ``outdir`` that is or holds a file or folder the stack was read from (its
        folder, listing, lights, intensities, mask, ground truth), the working
        directory or the home folder is refused all the same, as by ``reconstruct``.
    mesh_format : {"ply", "obj", "stl", "glb"}

    Returns
    -------
    outdir : Path

    Raises
    ------
    PhotostereoError
        A bad argument, a non-empty ``outdir`` without ``force``, an ``outdir``
        that is or holds what the stack was read from, or a folder that cannot be
        written.

    References
    ----------
    .. [1] The OUTDIR layout of the README, section "What OUTDIR holds".
    .. [2] The output-folder rules of the README, section "What OUTDIR holds" (temporary
           folder, one atomic move; Linux renameat2(2) for the exchange).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> import photostereo as ps
    >>> from photostereo import synthetic
    >>> stack = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, polar_deg=45.0)).to_stack()
    >>> result = ps.reconstruct(stack, "lambertian-robust", make_mesh=False)
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     out = ps.save(result, Path(folder) / "out")
    ...     print(np.load(out / "normals.npy").shape, (out / "report.json").exists())
    (24, 24, 3) True
    """
    from photostereo.io import atomic_directory
    from photostereo.mesh import MESH_FORMATS
    from photostereo.pipeline import Reconstruction

    check_type("reconstruction", reconstruction, Reconstruction, "a Reconstruction (from photostereo.reconstruct)")
    check_path("outdir", outdir)
    check_type("force", force, (bool, np.bool_), "True or False")
    check_option("mesh_format", mesh_format, tuple(MESH_FORMATS.values()))
    with atomic_directory(outdir, force=force, reads=stack_paths(reconstruction.stack_info)) as tmp:
        write_outputs(tmp, reconstruction, mesh_format=mesh_format, command="photostereo.save")
    return Path(outdir)


STACK_PATH_KEYS = ("folder", "listing", "light_directions", "light_intensities", "mask", "normals_gt")
"""The entries of a stack's ``source`` (:func:`stack_summary`) that name the files and folders it was read from."""


def stack_paths(stack_info: dict) -> list[str]:
    """The files and folders a reconstruction's stack was read from, which :func:`save` may not write over."""
    return [stack_info[key] for key in STACK_PATH_KEYS if isinstance(stack_info.get(key), str)]
