"""Compile photostereo's numba kernels ahead of the first real run.

The solvers' kernels are compiled by numba on first use and cached on disk
(``cache=True``), which costs about 11 s of CPU on the first run of a fresh
install and nothing afterwards. ``make install`` runs this module once, so the
first reconstruction is as fast as later ones::

    python -m photostereo.precompile

It reconstructs a small synthetic stack of the same kind as real input (16-bit
RGB, cast shadows) with every compiled path a run can take: the official
baseline's pass over the observations, the rough models' normal equations,
model selection, the shape-aware passes, and the lsq and bilateral integrators' multigrid.
Numba compiles per argument type, so the stack goes through the same loading
conversions as a stack read from disk, and 8-bit (sRGB too), 16-bit sRGB and float copies of
its images through the loader's conversion.
"""

from __future__ import annotations

import sys
import time

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["PATHS", "warm_up_runs", "warm_up"]


PATHS = (
    ("lambertian", "lsq"),
    ("auto", "lsq"),
    ("oren-nayar", "bilateral"),
    ("fujii", "dct"),
    ("eon", "fc"),
    ("oren-nayar-full", "lsq"),
    ("lambertian+specular", "lsq"),
    ("oren-nayar+specular", "dct"),
    ("fujii+specular", "fc"),
)
"""(model, integrator) pairs reconstructed; together they reach every compiled kernel."""


def warm_up_runs() -> list[tuple[str, str, dict]]:
    """The (model, integrator, estimate options) of :func:`warm_up`'s reconstructions of
    :data:`PATHS`: the rough models per scene and per pixel, the others with their defaults
    (``reconstruct`` refuses a roughness mode that a model would ignore).

    References
    ----------
    .. [1] The set-up of the README, section "Quick start" (``make install`` runs
           ``python -m photostereo.precompile``).

    Examples
    --------
    >>> from photostereo.precompile import warm_up_runs
    >>> [run for run in warm_up_runs() if run[0] == "oren-nayar"]
    [('oren-nayar', 'bilateral', {'roughness_mode': 'scene'}), ('oren-nayar', 'bilateral', {'roughness_mode': 'pixel'})]
    """
    from photostereo.estimate import options_used

    return [(model, integrator, {"roughness_mode": mode} if mode else {})
            for model, integrator in PATHS
            for mode in (("scene", "pixel") if options_used(model)["roughness_mode"] else (None,))]


def warm_up(shape: tuple[int, int] = (40, 40)) -> float:
    """Run every compiled path once on a small synthetic stack; return the seconds taken.

    Parameters
    ----------
    shape : (H, W)
        Size of the synthetic stack; small, since only the compilation matters.

    Returns
    -------
    seconds : float
        Wall time of the whole warm-up (compilation included on a cold cache).

    References
    ----------
    .. [1] Numba's on-disk cache of compiled functions (``cache=True``),
           https://numba.readthedocs.io.

    Examples
    --------
    Not run with the tests (``+SKIP``): it compiles every numba kernel and writes numba's
    cache files beside the package, seconds of CPU.

    >>> from photostereo.precompile import warm_up
    >>> warm_up((16, 16)) > 0  # doctest: +SKIP
    True
    """
    from photostereo import synthetic
    from photostereo.pipeline import reconstruct

    start = time.perf_counter()
    surface = synthetic.sphere(shape)
    lights = synthetic.grid_lights(cols=4, rows=3, max_polar_deg=45.0)
    scene = synthetic.render(surface, lights, model="oren-nayar", roughness=0.4, channels=3,
                             albedo=synthetic.textured_albedo(shape, 3, seed=1), shadows="cast",
                             noise=0.001, bit_depth=16, seed=1)
    stack = scene.to_stack()
    _warm_loading(scene)
    for model, integrator, options in warm_up_runs():
        reconstruct(stack, model, integrator, estimate_options=options, make_mesh=False)
    # the weighted normal equations of --loss (numba compiles them apart: float weights, not flags)
    reconstruct(stack, "oren-nayar", "lsq", estimate_options={"loss": "cauchy"}, make_mesh=False)
    # the shape-aware passes' compiled shadow march and one bounce: the default's decision
    # declines them on a sphere, so they are asked for here
    reconstruct(stack, "auto", "lsq", make_mesh=False, shape_aware="shadows+interreflections")
    return time.perf_counter() - start


def _warm_loading(scene) -> None:
    """The loader's conversion of the pixel types a decoder gives besides linear uint16 (numba
    compiles one per type): uint8 (sRGB too), uint16 as sRGB and float32, from ``scene``'s 16-bit
    raw images; and the banded loader's flags of each type (:func:`photostereo.io.flag_frame`)."""
    import numpy as np

    from photostereo.io import build_stack, flag_frame

    eight_bit, floats = (scene.raw_images >> 8).astype(np.uint8), (scene.raw_images / 65535.0).astype(np.float32)
    for images, srgb in ((eight_bit, False), (eight_bit, True), (scene.raw_images, True), (floats, False)):
        build_stack(list(images), scene.light_directions, scene.light_intensities, scene.mask, srgb=srgb)
    for images in (scene.raw_images, eight_bit, floats):
        flag_frame(images[0], scene.mask, np.empty(int(scene.mask.sum()), dtype=bool))


def main() -> int:
    seconds = warm_up()
    print(f"photostereo: compiled kernels ready ({seconds:.1f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
