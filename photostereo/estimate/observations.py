"""Which observations a fit uses: per-pixel rank trimming of the usable ones.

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

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["DEFAULT_TRIM", "MIN_KEPT", "check_trim", "rank_trim", "rank_trim_reference"]


DEFAULT_TRIM = (0.1, 0.5)
"""(darkest, brightest) fractions dropped per pixel, chosen by leave-one-object-out
over the ten DiLiGenT crops (benchmarks/bench_trimming.py; grid darkest 0-0.3,
brightest 0-0.6): nine of the ten held-out choices were (0.1, 0.5) and one
(0.1, 0.4); robust Lambertian's crop mean went from 15.27 deg to 11.39 deg held
out (11.20 deg when tuned on all ten), better on every crop."""

MIN_KEPT = 3
"""A pixel keeps at least this many observations (a normal has three unknowns):
where trimming would leave fewer, the pixel keeps all its usable observations."""


def check_trim(trim) -> tuple[float, float]:
    """Validate ``(darkest, brightest)`` fractions: each in [0, 1), together below 1.

    References
    ----------
    .. [1] The observation trimming of the README, section "Using it" (``--trim``), and
           BENCHMARKS.md (``bench_trimming``).

    Examples
    --------
    >>> from photostereo.errors import PhotostereoError
    >>> from photostereo.estimate.observations import check_trim
    >>> check_trim((0.1, 0.5))
    (0.1, 0.5)
    >>> try:
    ...     check_trim((0.6, 0.5))
    ... except PhotostereoError as error:
    ...     print(error)
    trim: fractions must lie in [0, 1) and sum below 1, got 0.6 and 0.5
    """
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

    References
    ----------
    .. [1] The observation trimming of the README, section "Using it" (``--trim``), and
           BENCHMARKS.md (``bench_trimming``).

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
    """:func:`rank_trim` pixel by pixel in plain Python: slow, for the tests.

    References
    ----------
    .. [1] The observation trimming of the README, section "Using it" (``--trim``), and
           BENCHMARKS.md (``bench_trimming``).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.estimate.observations import rank_trim, rank_trim_reference
    >>> rng = np.random.default_rng(0)
    >>> intensities, usable = rng.random((20, 50)), rng.random((20, 50)) > 0.2
    >>> bool((rank_trim_reference(intensities, usable, (0.1, 0.5)) == rank_trim(intensities, usable, (0.1, 0.5))).all())
    True
    """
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
