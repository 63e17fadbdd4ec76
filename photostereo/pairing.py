"""Does the image-light pairing fit? A check of the order in which images meet their lights.

A lights file lists one direction per row and says nothing about which image each
row belongs to: photostereo pairs them in the stack's image order (``filenames.txt``,
a listing, or the folder's names in natural order). A lights file written for the
plain-text order of the names (``img_1, img_10, img_11, img_2, ...``) then meets the
wrong images, and every normal comes out wrong with nothing to show for it but the
fit's residual. The check here re-fits a subsample of pixels under the plain-text
order and compares the residuals.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from photostereo.errors import PhotostereoWarning

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["check_pairing", "check_stack_pairing"]


CHECK_PIXELS = 4000
"""Mask pixels (about) on which the two pairings are fitted: two robust Lambertian fits
of this size take milliseconds, and their median residuals are stable to a few percent."""

MUCH_LOWER = 0.5
"""The other pairing is reported when its median residual is below this fraction of the given one's."""


def plain_text_order(names: list[str]) -> list[int] | None:
    """Indices of the images in plain-text order of their names, or None when that is the given order."""
    order = sorted(range(len(names)), key=lambda i: Path(names[i]).name)
    return None if order == list(range(len(names))) else order


def _median_residual(intensities: np.ndarray, usable: np.ndarray, lights: np.ndarray) -> float:
    """Median over pixels of the robust Lambertian fit's RMS residual, relative to the median albedo."""
    from photostereo.estimate import fit_lambertian_robust

    fit = fit_lambertian_robust(intensities, lights, usable)
    good = fit.valid & np.isfinite(fit.residual)
    if not good.any():
        return float("nan")
    return float(np.median(fit.residual[good]) / max(float(np.median(fit.albedo[good])), 1e-12))


def check_pairing(stack) -> dict | None:
    """Compare the fit of the given image-light pairing with the plain-text order's.

    The images are re-paired with the same lights (directions and intensities) in
    the plain-text order of their file names and a robust Lambertian fit is run under both pairings on about
    :data:`CHECK_PIXELS` mask pixels (every n-th row and column). The residual is
    each pixel's RMS misfit divided by the median albedo, so that both pairings are
    measured in the same units; a right pairing typically leaves a few percent, a
    shuffled one several times more. When the plain-text pairing's median is below
    :data:`MUCH_LOWER` of the given one's, a :class:`PhotostereoWarning` gives both
    figures.

    Parameters
    ----------
    stack : ImageStack or LazyStack
        With ``source["images"]``, the image names in the stack's order.

    Returns
    -------
    check : dict or None
        ``{"given_order_residual", "plain_text_order_residual", "plain_text_order_fits_better"}``;
        None when the names are already in plain-text order (nothing to compare).

    References
    ----------
    .. [1] The image-light pairing check of the README, section "Using it".

    Examples
    --------
    >>> import dataclasses
    >>> from photostereo import synthetic
    >>> from photostereo.pairing import check_pairing
    >>> stack = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(10, polar_deg=45.0)).to_stack()
    >>> named = dataclasses.replace(stack, source={"images": [f"img_{k + 1}.png" for k in range(10)]})
    >>> check = check_pairing(named)  # plain-text order would be img_1, img_10, img_2, ...
    >>> check["plain_text_order_fits_better"], check["given_order_residual"] < check["plain_text_order_residual"]
    (False, True)
    """
    from photostereo.estimate import masked_observations
    from photostereo.tiles import strided_substack

    names = [str(n) for n in stack.source.get("images", [])]
    order = plain_text_order(names) if len(names) == stack.num_lights else None
    if order is None:
        return None
    stride = max(1, math.ceil(math.sqrt(int(stack.mask.sum()) / CHECK_PIXELS)))
    sub = strided_substack(stack, stride)
    # Light k's intensity was divided out of the image it was paired with; re-paired,
    # image order[k] meets light k, so its own light's intensity comes back in and k's goes out.
    scale = sub.light_intensities[order] / np.maximum(sub.light_intensities, 1e-300)
    repaired = replace(sub, images=(sub.images[order] * scale[:, None, None, :]).astype(np.float32),
                       saturated=sub.saturated[order], dark=sub.dark[order])
    given = _median_residual(*masked_observations(sub), sub.light_directions)
    plain = _median_residual(*masked_observations(repaired), sub.light_directions)
    better = bool(plain < MUCH_LOWER * given)
    if better:
        shown = ", ".join(Path(names[i]).name for i in order[:3])
        warnings.warn(
            f"{stack.source.get('light_directions') or 'lights'}: the lights fit the images much better in "
            f"plain-text order of their names ({shown}, ...: median residual {plain:.4f} of the albedo) than in "
            f"the order used ({', '.join(Path(n).name for n in names[:3])}, ...: {given:.4f}); if the lights "
            "file follows plain-text order, list the images in that order in filenames.txt",
            PhotostereoWarning, stacklevel=2)
    return {"given_order_residual": given, "plain_text_order_residual": plain,
            "plain_text_order_fits_better": better}


def check_stack_pairing(stack) -> None:
    """:func:`check_pairing` once per loaded stack, its result kept in ``source["pairing"]["check"]``.

    Every command that estimates from a stack whose loader reported a pairing runs it
    (``reconstruct`` and ``compare``), so that mis-paired lights are warned about whichever
    is run; a stack checked before is not checked again.

    Parameters
    ----------
    stack : ImageStack or LazyStack

    References
    ----------
    .. [1] The image-light pairing check of the README, section "Using it".

    Examples
    --------
    >>> from photostereo import synthetic
    >>> from photostereo.pairing import check_stack_pairing
    >>> stack = synthetic.render(synthetic.sphere((16, 16)), synthetic.ring_lights(6)).to_stack()
    >>> check_stack_pairing(stack), "pairing" in stack.source  # arrays: no pairing to check
    (None, False)
    """
    pairing = stack.source.get("pairing")
    if pairing is not None and "check" not in pairing:
        pairing["check"] = check_pairing(stack)  # warns when the plain-text order fits much better
