"""Which observations a fit uses: robust Lambertian's shadow rule, per-pixel rank trimming.

On real captures the observations that break a diffuse model sit at the two ends
of each pixel's intensity ranking: the brightest carry specular highlights and
interreflections, the darkest cast shadows and the noise floor. Dropping a fixed
fraction of each end, per pixel, removes most of them without any model of them;
what is left is fitted by whichever diffuse model was asked for.
"""

from __future__ import annotations

import numpy as np

from photostereo.conventions import check_array
from photostereo.errors import PhotostereoError

DARK_OF_BRIGHTEST = 1.0 / 512.0
"""Robust Lambertian calls an observation dark (shadowed, or lost in the noise floor) when
it is at most this fraction of its pixel's brightest unsaturated observation, or within one
quantisation step of black (:func:`unshadowed`). Relative to the pixel, not to full scale, so
that the exposure does not decide it: on a noise-free 16-bit render scaled by 0.5 and 0.25 the
worst pixel moved 5.1 deg under the old rule (1/255 of full scale) and 0.007 deg under this one.
On the ten DiLiGenT crops (8-bit, where one step is the old 1/255) the fractions 0, 1/1024,
1/512, 1/255, 1/128 and 1/32 moved reading from 19.42 deg to 19.42, 19.42, 19.44, 19.47,
19.57 and 20.48 deg and every other crop by at most 0.001 deg up to 1/128: 1/512 is the
largest of these that keeps every crop within 0.02 deg of the old rule. (The 16-bit ball goes from
2.74 to 2.86 deg at any fraction: its floor is now one step, not 1/255 of full scale.)"""

DEFAULT_TRIM = (0.1, 0.5)
"""(darkest, brightest) fractions dropped per pixel, chosen by leave-one-object-out
over the ten DiLiGenT crops (benchmarks/bench_trimming.py; grid darkest 0-0.3,
brightest 0-0.6): nine of the ten held-out choices were (0.1, 0.5) and one
(0.1, 0.4); robust Lambertian's crop mean went from 15.27 deg to 11.39 deg held
out (11.20 deg when tuned on all ten), better on every crop."""

MIN_KEPT = 3
"""A pixel keeps at least this many observations (a normal has three unknowns):
where trimming would leave fewer, the pixel keeps all its usable observations."""


def quantisation_dark(stack) -> np.ndarray:
    """(K, P) bool over the mask: the stack's dark flags, less those that only the loader's
    full-scale rule set (brightest raw channel at most :data:`photostereo.io.DARK_FRACTION`
    of full scale but more than one quantisation step above black).

    For 8-bit images the two rules are one (1/255 of full scale is one step), so the
    flags are kept as they are; 16-bit and float values are recovered from the images and
    the light intensities divided out (float images have no step: only 0 stays dark).
    """
    from photostereo.io import DARK_FRACTION

    dark = stack.dark[:, stack.mask]
    if stack.bit_depth <= 8:
        return dark
    step = 1.0 / (2.0 ** stack.bit_depth - 1.0) if stack.bit_depth <= 16 else 0.0
    raw = (stack.images[:, stack.mask, :] * stack.light_intensities[:, None, :].astype(np.float32)).max(axis=2)
    # slack of half a step (or a part in 1e6): the division by the intensities is rounded in float32
    only_full_scale = (raw > 1.5 * step) & (raw <= DARK_FRACTION * (1.0 + 1e-6))
    return dark & ~only_full_scale


def unshadowed(intensities: np.ndarray, saturated: np.ndarray, quantised_dark: np.ndarray,
               fraction: float = DARK_OF_BRIGHTEST) -> np.ndarray:
    """Robust Lambertian's usable observations: finite, unsaturated, and lit.

    An observation is dark when it is at most ``fraction`` of the brightest finite,
    unsaturated observation of its pixel, or ``quantised_dark``. Scaling the
    images scales both sides, so the set does not depend on the exposure.

    Parameters
    ----------
    intensities : (K, P) float
        Grey observations.
    saturated : (K, P) bool
        Observations at the sensor's maximum.
    quantised_dark : (K, P) bool
        The stack's dark flags within one quantisation step of black (:func:`quantisation_dark`).
    fraction : float
        :data:`DARK_OF_BRIGHTEST` by default.

    Returns
    -------
    usable : (K, P) bool
    """
    dims: dict = {}
    values = check_array("intensities", intensities, ("K", "P"), dtype_kind="fiu", dims=dims)
    saturated = check_array("saturated", saturated, ("K", "P"), dtype_kind="b", dims=dims)
    quantised_dark = check_array("quantised_dark", quantised_dark, ("K", "P"), dtype_kind="b", dims=dims)
    candidate = np.isfinite(values) & ~saturated
    brightest = np.where(candidate, values, -np.inf).max(axis=0, initial=-np.inf)
    return candidate & ~quantised_dark & (values > fraction * brightest[None, :])


def stack_unshadowed(stack, intensities: np.ndarray) -> np.ndarray:
    """:func:`unshadowed` for a stack (or a band of one) whose masked grey values are
    ``intensities`` (K, P): the set robust Lambertian fits."""
    return unshadowed(intensities, stack.saturated[:, stack.mask], quantisation_dark(stack))


def check_trim(trim) -> tuple[float, float]:
    """Validate ``(darkest, brightest)`` fractions: each in [0, 1), together below 1."""
    try:
        dark, bright = (float(v) for v in trim)
    except (TypeError, ValueError):
        raise PhotostereoError(f"trim: expected two fractions (darkest, brightest), got {trim!r}") from None
    if not (0.0 <= dark < 1.0 and 0.0 <= bright < 1.0 and dark + bright < 1.0):
        raise PhotostereoError(f"trim: fractions must lie in [0, 1) and sum below 1, got {dark:g} and {bright:g}")
    return dark, bright


def rank_trim(intensities: np.ndarray, usable: np.ndarray, trim=DEFAULT_TRIM) -> np.ndarray:
    """Drop each pixel's darkest and brightest usable observations.

    Of the n usable observations of a pixel, the ``floor(darkest * n)`` darkest
    and the ``floor(brightest * n)`` brightest are dropped (ties broken by light
    order). A pixel left with fewer than :data:`MIN_KEPT` keeps all n.

    Parameters
    ----------
    intensities : (K, P) float
        Grey observations.
    usable : (K, P) bool
        Observations neither dark nor saturated.
    trim : (float, float)
        Fractions of the darkest and brightest usable observations to drop;
        :data:`DEFAULT_TRIM` by default.

    Returns
    -------
    kept : (K, P) bool
        A subset of ``usable``.

    Examples
    --------
    >>> import numpy as np
    >>> values = np.array([[0.1], [0.5], [0.9], [0.3], [0.7], [0.2], [0.6], [0.8], [0.4], [1.0]])
    >>> rank_trim(values, np.ones_like(values, bool), (0.1, 0.5))[:, 0].astype(int)
    array([0, 1, 0, 1, 0, 1, 0, 0, 1, 0])
    """
    dims: dict = {}
    values = check_array("intensities", intensities, ("K", "P"), dtype_kind="fiu", dims=dims)
    usable = check_array("usable", usable, ("K", "P"), dtype_kind="b", dims=dims)
    dark, bright = check_trim(trim)
    # Rank of each observation among its pixel's usable ones (unusable sort last).
    order = np.argsort(np.where(usable, values, np.inf), axis=0, kind="stable")
    rank = np.empty_like(order)
    np.put_along_axis(rank, order, np.broadcast_to(np.arange(values.shape[0])[:, None], order.shape), axis=0)
    count = usable.sum(axis=0)
    low = np.floor(dark * count).astype(np.int64)
    high = count - np.floor(bright * count).astype(np.int64)
    kept = usable & (rank >= low) & (rank < high)
    too_few = high - low < MIN_KEPT
    kept[:, too_few] = usable[:, too_few]
    return kept


def rank_trim_reference(intensities: np.ndarray, usable: np.ndarray, trim=DEFAULT_TRIM) -> np.ndarray:
    """:func:`rank_trim` pixel by pixel in plain Python: slow, for the tests."""
    dark, bright = check_trim(trim)
    kept = np.zeros(usable.shape, dtype=bool)
    for pixel in range(usable.shape[1]):
        lights = [k for k in range(usable.shape[0]) if usable[k, pixel]]
        lights.sort(key=lambda k: intensities[k, pixel])  # stable: ties stay in light order
        n = len(lights)
        low, high = int(np.floor(dark * n)), n - int(np.floor(bright * n))
        for k in (lights if high - low < MIN_KEPT else lights[low:high]):
            kept[k, pixel] = True
    return kept

