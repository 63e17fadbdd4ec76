"""The result types that every normal-estimation solver returns."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["PixelFit", "NormalEstimate"]


def _summary(kind: str, size: str, pixels, fit) -> str:
    """A few lines of key figures of a PixelFit or NormalEstimate (over ``pixels`` pixels), for its repr."""
    info = fit.info
    valid = fit.valid
    head = f"{kind}(model {info.get('model', '?')!r}, {size}, {int(valid.sum())} of {pixels} pixels valid"
    figures = []
    residual = fit.residual[valid]
    if residual.size:
        figures.append(f"residual median {float(np.nanmedian(residual)):.3g}")
    if fit.roughness is not None and np.isfinite(fit.roughness[valid]).any():
        figures.append(f"roughness mean {float(np.nanmean(fit.roughness[valid])):.3g} "
                       f"{info.get('roughness_unit', '')}".rstrip())
    if fit.converged is not None:
        figures.append(f"converged {int(fit.converged[valid].sum())}/{int(valid.sum())}")
    if fit.iterations is not None and valid.any():
        figures.append(f"iterations mean {float(fit.iterations[valid].mean()):.3g}")
    seconds = info.get("timings", {}).get("total", info.get("seconds"))
    if seconds is not None:
        figures.append(f"{seconds:.3g} s")
    return head + (",\n  " + ", ".join(figures) if figures else "") + ")"


@dataclass
class PixelFit:
    """A solver's output over P pixels (the flattened masked pixels, or one tile).

    Attributes
    ----------
    normals : (P, 3) float64
        Unit normals in the camera frame; rows of NaN where ``valid`` is False.
    albedo : (P,) float64
        Albedo of the grey signal, in the units where a Lambertian pixel reads
        ``albedo * max(0, n . l)``.
    valid : (P,) bool
        Pixels with enough usable observations for a trustworthy estimate.
    residual : (P,) float64
        RMS of (model - observed) over the observations used.
    roughness : (P,) float64 or None
        Fitted roughness (Oren-Nayar sigma in radians, Fujii/EON r in [0, 1]).
    iterations : (P,) int32 or None
    converged : (P,) bool or None
    uncertainty : (P,) float64 or None
        Angular standard deviation of the normal in degrees (Gauss-Newton covariance).
    specular : (P, J) float64 or None
        Diffuse + specular models: the weights of the J specular lobes.
    info : dict
        Small summary: model, parameters, scene roughness, convergence counts, timings.

    References
    ----------
    .. [1] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.estimate import fit_lambertian
    >>> from photostereo.reflectance import radiance
    >>> lights = synthetic.ring_lights(6)
    >>> fit = fit_lambertian(radiance("lambertian", np.array([[0.0, 0.0, 1.0]]), lights, 0.5, 0.0), lights)
    >>> fit.normals.shape, fit.valid.tolist(), round(float(fit.albedo[0]), 3)
    ((1, 3), [True], 0.5)
    """

    normals: np.ndarray
    albedo: np.ndarray
    valid: np.ndarray
    residual: np.ndarray
    roughness: np.ndarray | None = None
    iterations: np.ndarray | None = None
    converged: np.ndarray | None = None
    uncertainty: np.ndarray | None = None
    specular: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    def __repr__(self) -> str:
        return _summary("PixelFit", f"{len(self.valid)} pixels", len(self.valid), self)


@dataclass
class NormalEstimate:
    """A solver's output as (H, W) maps over a whole stack.

    Attributes
    ----------
    normals : (H, W, 3) float32
        Unit normals in the camera frame, NaN outside the mask and where invalid.
    albedo : (H, W, C) float32
        Per-channel albedo (``I_c = albedo_c * shading``), NaN where normals are.
    valid : (H, W) bool
        Pixels inside the mask whose estimate can be trusted.
    residual : (H, W) float32
        RMS residual of the grey fit, NaN outside.
    roughness : (H, W) float32 or None
        Oren-Nayar sigma (radians) or Fujii/EON r ([0, 1]); ``info["roughness_unit"]``.
    uncertainty : (H, W) float32 or None
        Angular standard deviation of the normal, degrees.
    iterations : (H, W) int32 or None
    converged : (H, W) bool or None
    specular : (H, W, J) float32 or None
        Diffuse + specular models: the weights of the J specular lobes (the
        specular map; the lobes' widths are ``info["specular"]["lobe_alphas"]``).
    info : dict
        Model, parameters, timings, convergence statistics.

    References
    ----------
    .. [1] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.

    Examples
    --------
    >>> from photostereo import synthetic
    >>> scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.grid_lights(4, 3), albedo=0.6)
    >>> stack = scene.to_stack()
    >>> from photostereo.estimate import estimate_normals
    >>> est = estimate_normals(stack, "lambertian-robust")
    >>> est.normals.shape, est.albedo.shape, int(est.valid.sum()), est.roughness is None
    ((24, 24, 3), (24, 24, 1), 368, True)
    """

    normals: np.ndarray
    albedo: np.ndarray
    valid: np.ndarray
    residual: np.ndarray
    roughness: np.ndarray | None = None
    uncertainty: np.ndarray | None = None
    iterations: np.ndarray | None = None
    converged: np.ndarray | None = None
    specular: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    @property
    def lobe_alphas(self) -> list | None:
        """The GGX widths of :attr:`specular`'s lobes (``info["specular"]["lobe_alphas"]``), None
        for the diffuse models."""
        return (self.info.get("specular") or {}).get("lobe_alphas")

    def __repr__(self) -> str:
        h, w = self.valid.shape
        return _summary("NormalEstimate", f"{w}x{h} px", self.info.get("pixels", "?"), self)
