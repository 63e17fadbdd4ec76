"""A noise model estimated once from the data: ``variance(I) = offset + gain * I``.

Shot noise grows with the signal and read noise does not, so the variance of an
observation is affine in its intensity (Foi et al. 2008). The two coefficients
come from the residuals of a first (robust Lambertian) fit where it predicts the
observation lit. That fit's misfit on a rough surface is far larger than the
noise but smooth across the image, so the residuals are differenced twice along
rows and columns of pixels under the same light (``r[i-1] - 2 r[i] + r[i+1]``):
a misfit that varies linearly across three pixels cancels, the noise adds (six
times the variance). The differences are sorted by intensity into equal-count
bins, each bin's variance is taken robustly (1.4826 x the median absolute
deviation, so that cast shadows, highlights and edges the fit missed do not
count), and the line is fitted to the bins by least squares with non-negative
coefficients (on a stack of more than :data:`MAX_DIFFERENCES` differences, to every
s-th run's: their sampling error is negligible long before). Each residual is first
scaled by ``sqrt(n / (n - 3))``: a pixel's three fitted parameters take that share of
its ``n`` observations' variance (the Neyman-Scott bias of per-pixel variances).

Both coefficients scale with the images (``offset`` with the square of the
exposure, ``gain`` with it), so what the model decides (which observations are
dark, how strong the evidence for a model is) does not depend on the exposure,
unlike a fixed fraction of full scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from photostereo.conventions import MAD_TO_SD, check_array
from photostereo.errors import PhotostereoError
from photostereo.scratch import OBSERVATIONS, scratch_array

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["NoiseModel", "estimate_noise", "MAX_DIFFERENCES"]


DARK_SIGMAS = 3.0
"""An observation below this many noise standard deviations above the black level is dark
(shadowed): pure noise exceeds it in 0.13% of the observations. On a textured blob with
cast shadows, 24 lights, 1% noise, sigma 0.4, the Oren-Nayar fit gets 2.08, 1.16, 0.93,
0.93 and 0.95 deg at 1, 2, 3, 4 and 5 standard deviations: 3 is the least that keeps the
shadows out."""

PIXEL_PARAMETERS = 3
"""The parameters a Lambertian fit gives each pixel (the normal's two angles and the albedo)."""

MIN_DOF = 1
"""Pixels need more used observations than their 3 fitted parameters to say anything about the noise."""

BINS = 16
"""Equal-count intensity bins of the variance fit."""

MAX_DIFFERENCES = 2_000_000
"""About the most second differences (lights x runs of three pixels) the model is estimated
from: a larger stack's runs are thinned evenly (:func:`_runs`). Its 16 bins then hold 125,000
differences each, whose robust spread has a standard error of 0.33% (1.17 / sqrt(n)). On the
DiLiGenT cat crop (8.2 million, 1.6 million kept) the offset moves 0.4%, the gain 0.7% and
the dark threshold 0.17%; ``estimate_normals(cat, "oren-nayar")``, which estimates the
model twice, took 0.51-0.80x the time it took with all of them (A/B runs on 2 shared cores,
loads 1.9-6.4). The line's fit to 16 bins errs by about 0.5% at that size (other samples
of the same count: -0.3 to +1.3%): harvest's threshold moved 0.84%, its Oren-Nayar error
35.32 -> 35.24 deg, the most of any real stack."""


@dataclass(frozen=True)
class NoiseModel:
    """``variance(I) = offset + gain * max(I, 0)`` in the units of the grey observations.

    Attributes
    ----------
    offset : float
        Variance at the black level (read noise and quantisation), >= 0.
    gain : float
        Variance per unit of intensity (shot noise), >= 0.
    black_level : float
        Grey value of no light (the loaders subtract none: 0).
    observations : int
        Residuals the model was estimated from.

    References
    ----------
    .. [1] Foi, A., Trimeche, M., Katkovnik, V., & Egiazarian, K. (2008). Practical
           Poissonian-Gaussian noise modeling and fitting for single-image raw-data. IEEE
           Transactions on Image Processing, 17(10), 1737-1754.

    Examples
    --------
    >>> from photostereo.noise import NoiseModel
    >>> model = NoiseModel(offset=1e-6, gain=1e-4, black_level=0.0, observations=1000)
    >>> round(float(model.variance(0.5)), 6)
    5.1e-05
    """

    offset: float
    gain: float
    black_level: float = 0.0
    observations: int = 0

    def variance(self, intensity) -> np.ndarray:
        """Noise variance of observations of the given grey value(s), float64."""
        level = np.maximum(np.asarray(intensity, dtype=np.float64) - self.black_level, 0.0)
        return self.offset + self.gain * level

    def std(self, intensity) -> np.ndarray:
        """Noise standard deviation of observations of the given grey value(s), float64."""
        return np.sqrt(self.variance(intensity))

    def dark_threshold(self, sigmas: float = DARK_SIGMAS) -> float:
        """Grey value ``t`` below which an observation is taken for a shadow.

        ``t`` is ``sigmas`` standard deviations of an observation of ``t`` above
        black, ``t - black = sigmas sqrt(offset + gain (t - black))``: with read
        noise alone, ``sigmas sqrt(offset)``; with shot noise alone (an offset
        estimated as 0) still above black, ``sigmas^2 gain``.
        """
        k2 = sigmas * sigmas
        return float(self.black_level + 0.5 * (k2 * self.gain + np.sqrt((k2 * self.gain) ** 2 + 4.0 * k2 * self.offset)))

    @property
    def measured(self) -> bool:
        """Whether the model says anything about the noise: estimated from some residuals,
        or given with a non-zero coefficient. :func:`estimate_noise` returns ``offset = gain = 0``
        from no residual at all (3 lights: each pixel's 3 parameters take all its observations;
        or no run of three fitted pixels), which is no measurement of zero noise."""
        return self.observations > 0 or self.offset > 0.0 or self.gain > 0.0

    def usable(self, intensities, saturated, unmeasured=None) -> np.ndarray:
        """(K, P) bool: finite, not saturated, and above :meth:`dark_threshold`.

        The shadow rule: an observation that is dark at this threshold is left
        out as shadowed whatever a model predicts for it (where the model
        predicts it lit, it is a cast shadow or an occlusion the model has no
        term for; where unlit, it carries no information about the normal).

        ``unmeasured`` ((K, P) bool, optional; the loader's flags) decides instead
        when no model could be measured, K being at most :data:`PIXEL_PARAMETERS`
        (no residual exists): the threshold would be the black level, and the
        noise of every shadow would count as light (3 lights, 0.1% noise: pixels
        lit by two of them were fitted, 13 degrees off). With more lights a model
        goes unmeasured where the loader's flags themselves left too few
        observations (float images far below 1) or the mask has no run of three
        pixels; there the flags are no better a rule and the threshold stays.
        """
        values = np.asarray(intensities)
        if unmeasured is not None and not self.measured and values.shape[0] <= PIXEL_PARAMETERS:
            lit = np.asarray(unmeasured, dtype=bool)
        else:
            lit = values > self.dark_threshold()
        return np.isfinite(values) & ~np.asarray(saturated, dtype=bool) & lit

    @classmethod
    def from_dict(cls, record: dict) -> "NoiseModel":
        """The model back from :meth:`as_dict` (e.g. from an estimate's ``info["noise"]``)."""
        return cls(float(record["offset"]), float(record["gain"]), float(record["black_level"]),
                   int(record["observations"]))

    def as_dict(self) -> dict:
        """For ``report.json``: the coefficients, the threshold and the sd at black and at 0.5."""
        return {"variance": "offset + gain * intensity", "offset": self.offset, "gain": self.gain,
                "black_level": self.black_level, "dark_threshold": self.dark_threshold(),
                "dark_sigmas": DARK_SIGMAS, "std_at_black": float(np.sqrt(self.offset)),
                "std_at_half": float(self.std(self.black_level + 0.5)), "observations": self.observations}


def estimate_noise(intensities, used, lights, normals, albedo, mask, bins: int = BINS,
                   max_differences: int | None = MAX_DIFFERENCES) -> NoiseModel:
    """Fit :class:`NoiseModel` to neighbour differences of a Lambertian fit's residuals.

    Parameters
    ----------
    intensities : (K, P) float
        Grey observations of the P pixels of ``mask``.
    used : (K, P) bool
        The observations the fit used.
    lights : (K, 3) float
        Unit light directions.
    normals : (P, 3) float
        The fit's normals (NaN rows where it failed).
    albedo : (P,) float
        The fit's albedo.
    mask : (H, W) bool
        Where the P pixels are (row-major): runs of three pixels along a row or
        a column are differenced.
    bins : int
        Equal-count intensity bins (fewer when there are few differences).
    max_differences : int or None
        Above this many candidate differences (lights x runs), every s-th run along the
        rows and every s-th along the columns is taken, the fewest s that bring them to
        it; None takes them all.

    Returns
    -------
    noise : NoiseModel
        ``offset = gain = 0`` when no run of three pixels has a residual each.

    References
    ----------
    .. [1] Foi, A., Trimeche, M., Katkovnik, V., & Egiazarian, K. (2008). Practical
           Poissonian-Gaussian noise modeling and fitting for single-image raw-data. IEEE
           Transactions on Image Processing, 17(10), 1737-1754.

    Examples
    --------
    >>> from photostereo import synthetic
    >>> from photostereo.estimate.lambertian import fit_lambertian_robust
    >>> from photostereo.noise import estimate_noise
    >>> scene = synthetic.render(synthetic.sphere((32, 32)), synthetic.grid_lights(4, 3), noise=0.01, seed=1)
    >>> stack = scene.to_stack()
    >>> grey, used = stack.grey()[:, stack.mask], stack.valid_observations()[:, stack.mask]
    >>> fit = fit_lambertian_robust(grey, stack.light_directions, used)
    >>> noise = estimate_noise(grey, used, stack.light_directions, fit.normals, fit.albedo, stack.mask)
    >>> round(noise.offset ** 0.5, 3), noise.observations > 1000
    (0.01, True)
    """
    return _estimate_noise(intensities, used, lights, normals, albedo, mask, bins, max_differences=max_differences)


def _estimate_noise(intensities, used, lights, normals, albedo, mask, bins: int = BINS, work=None,
                    max_differences: int | None = MAX_DIFFERENCES) -> NoiseModel:
    """:func:`estimate_noise`, the compiled passes' work arrays from ``work`` (a dict kept from
    one estimate to the next, :func:`photostereo._noise_kernels.work_array`) when given."""
    dims: dict = {}
    y = check_array("intensities", intensities, ("K", "P"), dtype_kind="fiu", dims=dims)
    used = check_array("used", used, ("K", "P"), dtype_kind="b", dims=dims)
    lights = np.asarray(check_array("lights", lights, ("K", 3), dtype_kind="f", dims=dims), np.float64)
    normals = np.asarray(check_array("normals", normals, ("P", 3), dtype_kind="f", dims=dims), np.float64)
    albedo = np.asarray(check_array("albedo", albedo, ("P",), dtype_kind="f", dims=dims), np.float64)
    mask = check_array("mask", mask, (None, None), dtype_kind="b")
    if int(mask.sum()) != dims["P"]:
        raise PhotostereoError(f"mask: holds {int(mask.sum())} pixels, the observations {dims['P']}")
    left, middle, right = _runs(mask, dims["K"], max_differences)
    if _noise_kernels is None:
        level, difference = _differences(np.asarray(y, np.float64), used, lights, normals, albedo, left, middle, right)
    else:
        residual = scratch_array(OBSERVATIONS, y.size).reshape(y.shape)
        _noise_kernels.residuals(np.ascontiguousarray(y, np.float32 if y.dtype == np.float32 else np.float64),
                                 np.ascontiguousarray(used), lights,
                                 np.ascontiguousarray(normals), albedo, residual)
        level, difference = _noise_kernels.second_differences(residual, lights, normals, albedo, left, middle, right,
                                                              work)
    if not difference.size:
        return NoiseModel(0.0, 0.0)
    parts = max(1, min(bins, difference.size // 32))
    edges = np.linspace(0, difference.size, parts + 1).astype(np.int64)
    if _noise_kernels is None:
        centres, spreads = _bin_statistics(level, difference, edges)
    else:
        centres, spreads = _noise_kernels.bin_statistics(level, difference, edges, work)
    offset, gain = _nonnegative_line(centres, spreads ** 2 / 6.0)  # 1 + 4 + 1 variances
    return NoiseModel(offset, gain, observations=int(difference.size))


try:  # the compiled passes; the NumPy ones below are their reference and fallback
    from photostereo import _noise_kernels
except ImportError:  # numba missing
    _noise_kernels = None


def _runs(mask: np.ndarray, num_lights: int = 1, max_differences: int | None = None
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R,) int64 indices among the mask's P pixels of the left (top), middle and right (bottom)
    pixel of every run of three along a row, then along a column; of every s-th of each, in
    raster order, where ``num_lights`` x all the runs exceed ``max_differences`` (None: all)."""
    index = np.full(mask.shape, -1, dtype=np.int64)
    index[mask] = np.arange(int(mask.sum()))
    runs = [(index[:, :-2], index[:, 1:-1], index[:, 2:]), (index[:-2, :], index[1:-1, :], index[2:, :])]
    ends = [(a >= 0) & (b >= 0) & (c >= 0) for a, b, c in runs]
    stride = _stride(num_lights * sum(int(inside.sum()) for inside in ends), max_differences)
    left, middle, right = (np.concatenate([run[i][inside][::stride] for run, inside in zip(runs, ends)])
                           for i in range(3))
    return left, middle, right


def _stride(candidates: int, max_differences: int | None) -> int:
    """The fewest s such that every s-th of ``candidates`` differences is at most ``max_differences``."""
    if max_differences is None or candidates <= max_differences:
        return 1
    return -(-candidates // max(int(max_differences), 1))


def _differences(y, used, lights, normals, albedo, left, middle, right) -> tuple[np.ndarray, np.ndarray]:
    """The finite second differences of the scaled residuals (light-major, then run) and the
    middle pixel's predicted level of each, (N,) float64 (what ``_noise_kernels`` compiles)."""
    fitted = np.all(np.isfinite(normals), axis=1) & np.isfinite(albedo)
    predicted = np.nan_to_num(albedo)[None, :] * (lights @ np.nan_to_num(normals).T)
    take = used & fitted[None, :] & (predicted > 0) & np.isfinite(y)
    counts = take.sum(axis=0)
    inflate = np.sqrt(counts / np.maximum(counts - 3, 1))  # (P,) Neyman-Scott
    residual = np.where(take & (counts > 3)[None, :], (y - predicted) * inflate[None, :], np.nan)
    difference = (residual[:, left] - 2.0 * residual[:, middle] + residual[:, right]).ravel()
    have = np.isfinite(difference)
    return predicted[:, middle].ravel()[have], difference[have]


def _bin_statistics(level, difference, edges) -> tuple[np.ndarray, np.ndarray]:
    """Median level and robust spread of the differences (1.4826 x their median absolute
    deviation) in each equal-count bin of ``edges``, (B,) float64 (what ``_noise_kernels``
    compiles)."""
    # Each bin needs its members, not their order: a partition at the bin edges is several
    # times cheaper than a full sort of the millions of differences. Every middle pixel
    # has a row and a column difference at one level, so ties are broken by position
    # (the key level + i * position, compared lexicographically), as a stable sort would.
    key = level + 1j * np.arange(level.size, dtype=np.float64)
    order = np.argpartition(key, edges[1:-1]) if edges.size > 2 else np.arange(level.size)
    level, difference = level[order], difference[order]
    centres = np.array([np.median(level[a:b]) for a, b in zip(edges[:-1], edges[1:])])
    spreads = np.array([MAD_TO_SD * np.median(np.abs(difference[a:b] - np.median(difference[a:b])))
                        for a, b in zip(edges[:-1], edges[1:])])
    return centres, spreads


def _nonnegative_line(x: np.ndarray, v: np.ndarray) -> tuple[float, float]:
    """Least-squares ``v = offset + gain x`` with both coefficients non-negative."""
    if x.size >= 2 and np.ptp(x) > 0:
        gain, offset = np.polyfit(x, v, 1)
        if offset >= 0 and gain >= 0:
            return float(offset), float(gain)
        through_zero = float(max(np.dot(x, v) / max(np.dot(x, x), 1e-300), 0.0))
        flat = float(max(v.mean(), 0.0))
        # the better of the two one-coefficient fits
        if np.sum((v - through_zero * x) ** 2) < np.sum((v - flat) ** 2):
            return 0.0, through_zero
        return flat, 0.0
    return float(max(v.mean(), 0.0)), 0.0
