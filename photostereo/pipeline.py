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


GRAZING_NZ = 0.3
"""Normals with ``n_z`` below this (more than 72.5 degrees from the view) weigh less in
the least-squares integration (:func:`integration_weights`); the constant of
:data:`photostereo.integrate.BILATERAL_GRAZING_NZ`."""

WEIGHT_FLOOR = 1e-4
"""Smallest integration weight: keeps every pair of the mask in the system."""


def integration_weights(estimate: NormalEstimate) -> np.ndarray:
    """Per-pixel confidence of the normals, for :func:`photostereo.integrate.integrate_lsq`.

    An inverse variance of the slope, up to a factor. The slope ``-n_x / n_z`` of
    a normal with angular error ``e`` is off by about ``e / n_z^2``, so a pixel
    weighs ``min(1, n_z / GRAZING_NZ)^4``; where the estimate has an uncertainty
    map (the rough models' angular standard deviation ``u``), also
    ``min(1, u_median / u)^2``, so that pixels less certain than the typical one
    pull their neighbours less. Floored at :data:`WEIGHT_FLOOR`.

    Parameters
    ----------
    estimate : NormalEstimate

    Returns
    -------
    weights : (H, W) float64
        In [WEIGHT_FLOOR, 1] on the valid pixels, 0 elsewhere.
    """
    valid = estimate.valid
    nz = np.nan_to_num(estimate.normals[..., 2].astype(np.float64))
    weights = np.minimum(np.maximum(nz, 0.0) / GRAZING_NZ, 1.0) ** 4
    if estimate.uncertainty is not None:
        u = estimate.uncertainty.astype(np.float64)
        known = valid & np.isfinite(u) & (u > 0)
        if known.any():
            typical = float(np.median(u[known]))
            weights = np.where(known, weights * np.minimum(1.0, typical / np.where(known, u, 1.0)) ** 2, weights)
    return np.where(valid, np.maximum(weights, WEIGHT_FLOOR), 0.0)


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
        Passed on to the two stages.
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

    from photostereo.integrate import integrate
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
        options = dict(integrate_options or {})
        if integrator == "lsq":
            options.setdefault("weights", integration_weights(est))
        height, integration = integrate(est.normals, est.valid, method=integrator, **options)
    timings["integrate"] = time.perf_counter() - t0

    mesh = None
    if make_mesh:
        t0 = time.perf_counter()
        with stage("mesh", "building the mesh"):
            mesh = height_to_mesh(height, est.valid, vertex_colors=albedo_colours(est.albedo))
        timings["mesh"] = time.perf_counter() - t0

    error = stats = None
    if stack.normals_gt is not None:
        error = angular_error(est.normals, stack.normals_gt, stack.mask)
        stats = error_statistics(error[stack.mask])
    return Reconstruction(estimate=est, height=height, integration=integration, mesh=mesh,
                          error=error, error_stats=stats, timings=timings)
