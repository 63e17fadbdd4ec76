"""The whole job in memory: stack -> normals -> height -> mesh (no file I/O here)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from photostereo.estimate import NormalEstimate, estimate_normals
from photostereo.evaluate import angular_error, error_statistics
from photostereo.stack import ImageStack


@dataclass
class Reconstruction:
    """Everything a reconstruction produced.

    Attributes
    ----------
    estimate : NormalEstimate
    height : (H, W) float32
        Pixel units along +z, NaN outside the valid mask.
    integration : object
        The integrator's result object (method, iterations, residual, seconds).
    mesh : trimesh.Trimesh or None
    error : (H, W) float64 or None
        Angular error in degrees where the stack has ground truth.
    error_stats : dict or None
    timings : dict
        Wall seconds of each stage.
    """

    estimate: NormalEstimate
    height: np.ndarray
    integration: object
    mesh: object | None
    error: np.ndarray | None = None
    error_stats: dict | None = None
    timings: dict = field(default_factory=dict)


def albedo_colours(albedo: np.ndarray) -> np.ndarray:
    """(H, W, C) albedo scaled to [0, 1] by its 99.5th percentile, for display.

    One factor for all channels, so the colour balance is kept.
    """
    finite = albedo[np.isfinite(albedo)]
    top = float(np.percentile(finite, 99.5)) if finite.size else 1.0
    return np.clip(np.nan_to_num(albedo / max(top, 1e-12)), 0.0, 1.0)


def reconstruct(
    stack: ImageStack,
    model: str = "lambertian-robust",
    integrator: str = "lsq",
    *,
    estimate_options: dict | None = None,
    integrate_options: dict | None = None,
    make_mesh: bool = True,
    progress=None,
    estimator=None,
) -> Reconstruction:
    """Run estimation, integration and meshing on a stack.

    Parameters
    ----------
    stack : ImageStack
    model : str
        See :func:`photostereo.estimate.estimate_normals`.
    integrator : str
        See :func:`photostereo.integrate.integrate`.
    estimate_options, integrate_options : dict, optional
        Passed on to the two stages; with ``"K"`` in ``integrate_options`` (a pinhole
        camera), the height is the camera-frame z of the back-projected depth, and
        the mesh its points.
    make_mesh : bool
    progress : object, optional
        Something with a ``stage(name, what)`` context manager (the CLI's
        progress reporter); stages are timed either way.
    estimator : callable, optional
        ``estimator(stack, model, **estimate_options) -> NormalEstimate`` in place of
        :func:`~photostereo.estimate.estimate_normals` (e.g. the tiled estimation of
        :mod:`photostereo.tiles`, whose stack only needs ``mask`` and ``normals_gt``).

    Returns
    -------
    result : Reconstruction
    """
    from contextlib import nullcontext

    from photostereo.integrate import backproject, integrate
    from photostereo.mesh import height_to_mesh

    timings: dict[str, float] = {}

    def stage(name, what):
        return progress.stage(name, what) if progress is not None else nullcontext()

    t0 = time.perf_counter()
    with stage("normals", f"estimating normals ({model})"):
        est = (estimator or estimate_normals)(stack, model, **(estimate_options or {}))
    timings["normals"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    with stage("integrate", f"integrating normals ({integrator})"):
        height, integration = integrate(est.normals, est.valid, method=integrator, **(integrate_options or {}))
        K = (integrate_options or {}).get("K")
        points = None
        if K is not None:
            # With a camera matrix the integrator returns depth: the mesh is back-projected,
            # the height is the camera-frame z.
            points = backproject(height, K)
            height = points[..., 2]
    timings["integrate"] = time.perf_counter() - t0

    mesh = None
    if make_mesh:
        t0 = time.perf_counter()
        with stage("mesh", "building the mesh"):
            mesh = height_to_mesh(height, est.valid, vertex_colors=albedo_colours(est.albedo), points=points)
        timings["mesh"] = time.perf_counter() - t0

    error = stats = None
    if stack.normals_gt is not None:
        error = angular_error(est.normals, stack.normals_gt, stack.mask)
        stats = error_statistics(error[stack.mask])
    return Reconstruction(estimate=est, height=height, integration=integration, mesh=mesh,
                          error=error, error_stats=stats, timings=timings)
