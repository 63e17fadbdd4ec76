"""Tests of the noise model and of what it decides: the dark threshold, shadows in noise,
and fits that do not depend on the exposure."""

import dataclasses

import numpy as np
import pytest

from photostereo import synthetic as sy
from photostereo.errors import PhotostereoError
from photostereo.estimate import MODELS, estimate_normals, fit_lambertian_robust, masked_observations
from photostereo.evaluate import angular_error, evaluate_normals
from photostereo.noise import NoiseModel, estimate_noise
from photostereo.reflectance import radiance
from photostereo.stack import ImageStack


def lambertian_fit(stack):
    intensities, usable = masked_observations(stack)
    fit = fit_lambertian_robust(intensities, stack.light_directions, usable)
    return intensities, usable, fit


def test_the_variance_line_is_recovered_with_shot_and_read_noise():
    surface = sy.bumps((48, 48), count=4, amplitude=6.0, width=8.0, seed=1)
    lights = sy.cone_lights(20, 40, seed=2)
    normals = surface.normals[surface.mask]
    signal = radiance("lambertian", normals, lights, 0.8, 0.0)
    offset, gain = 4e-6, 1e-4  # read noise 0.002, shot noise 0.01 at full scale
    rng = np.random.default_rng(3)
    observed = signal + rng.normal(0.0, 1.0, signal.shape) * np.sqrt(offset + gain * signal)
    usable = signal > 0.05
    fit = fit_lambertian_robust(observed, lights, usable)
    noise = estimate_noise(observed, usable, lights, fit.normals, fit.albedo, surface.mask)
    assert noise.offset == pytest.approx(offset, rel=0.3)
    assert noise.gain == pytest.approx(gain, rel=0.1)
    assert noise.observations > 10000


def test_a_rough_surface_misfit_is_not_counted_as_noise():
    """A Lambertian fit of an Oren-Nayar render is off by far more than the noise; the
    second differences between neighbours cancel that smooth misfit."""
    stack = sy.render(sy.sphere((48, 48)), sy.cone_lights(32, 45, seed=11), model="oren-nayar", roughness=0.4,
                      noise=0.002).to_stack()
    intensities, usable, fit = lambertian_fit(stack)
    residual = np.nanmedian(np.abs(fit.residual))
    assert residual > 0.005  # the Lambertian misfit
    noise = estimate_noise(intensities, usable, stack.light_directions, fit.normals, fit.albedo, stack.mask)
    assert np.sqrt(noise.offset + 0.5 * noise.gain) == pytest.approx(0.002, rel=0.3)


def test_the_model_scales_with_the_exposure():
    stack = sy.render(sy.sphere((40, 40)), sy.cone_lights(24, 45, seed=1), noise=0.004).to_stack()
    intensities, usable, fit = lambertian_fit(stack)
    lights = stack.light_directions
    full = estimate_noise(intensities, usable, lights, fit.normals, fit.albedo, stack.mask)
    half = estimate_noise(0.5 * intensities, usable, lights, fit.normals, 0.5 * fit.albedo, stack.mask)
    assert half.offset == pytest.approx(0.25 * full.offset, rel=1e-6)
    assert half.dark_threshold() == pytest.approx(0.5 * full.dark_threshold(), rel=1e-6)


def test_the_dark_threshold_and_usable_observations():
    assert NoiseModel(offset=1e-4, gain=0.0).dark_threshold() == pytest.approx(0.03)
    assert NoiseModel(offset=0.0, gain=1e-3).dark_threshold() == pytest.approx(9e-3)
    noise = NoiseModel(offset=1e-4, gain=1e-3)
    threshold = noise.dark_threshold()
    assert threshold == pytest.approx(3 * noise.std(threshold))  # 3 sd of its own level above black
    assert noise.std(0.5) == pytest.approx(np.sqrt(1e-4 + 5e-4))
    values = np.array([[threshold - 1e-3, threshold + 1e-3, np.nan, 0.9]])
    saturated = np.array([[False, False, False, True]])
    assert noise.usable(values, saturated).tolist() == [[False, True, False, False]]
    record = noise.as_dict()
    assert record["dark_threshold"] == pytest.approx(threshold) and record["std_at_black"] == pytest.approx(0.01)


def test_estimate_noise_checks_its_input():
    with pytest.raises(PhotostereoError, match="mask"):
        estimate_noise(np.ones((4, 3)), np.ones((4, 3), bool), np.eye(3)[[0, 1, 2, 2]] * 1.0,
                       np.tile([0.0, 0.0, 1.0], (3, 1)), np.ones(3), np.ones((2, 2), bool))
    empty = estimate_noise(np.ones((4, 3)), np.zeros((4, 3), bool), np.eye(3)[[0, 1, 2, 2]] * 1.0,
                           np.tile([0.0, 0.0, 1.0], (3, 1)), np.ones(3), np.ones((1, 3), bool))
    assert empty.offset == 0.0 and empty.gain == 0.0


@pytest.fixture(scope="module")
def noisy_blob():
    """Textured blob, cast shadows, 24 lights, 1% noise, sigma 0.4."""
    surface = sy.bumps((48, 48), count=6, amplitude=30.0, width=9.0, seed=0)
    albedo = sy.textured_albedo((48, 48), channels=1, seed=2)
    return sy.render(surface, sy.cone_lights(24, 45, seed=1), model="oren-nayar", roughness=0.4, albedo=albedo,
                     shadows="cast", noise=0.01).to_stack()


def test_shadows_in_one_percent_noise_are_shadows(noisy_blob):
    """Issue 15: 2.10 deg and sigma 0.429 with the fixed 1/255 dark threshold, which a
    third of the shadowed observations exceed."""
    stack = noisy_blob
    est = estimate_normals(stack, "oren-nayar")
    assert evaluate_normals(est.normals, stack.normals_gt, stack.mask)["mean"] <= 1.0
    assert est.info["roughness"] == pytest.approx(0.4, abs=0.01)
    noise = est.info["noise"]  # what report.json records
    assert noise["std_at_black"] == pytest.approx(0.01, rel=0.3)
    assert noise["dark_threshold"] == pytest.approx(3 * noise["std_at_black"], rel=0.05)


@pytest.fixture(scope="module")
def exposure_scene():
    """A noise-free 16-bit render that no candidate model fits exactly but EON (its multiple
    scattering), with cast shadows."""
    surface = sy.bumps((40, 40), count=5, amplitude=20.0, width=7.0, seed=3)
    albedo = sy.textured_albedo((40, 40), channels=1, seed=2)
    return sy.render(surface, sy.cone_lights(24, 45, seed=1), model="eon", roughness=0.7, albedo=albedo,
                     shadows="cast")


@pytest.fixture(scope="module")
def exposures(exposure_scene):
    """The render, and the same images at half and a quarter of the exposure, rounded to 16 bits."""

    def scaled(factor):
        raw = np.round(exposure_scene.raw_images.astype(np.float64) * factor).astype(np.uint16)
        return dataclasses.replace(exposure_scene, raw_images=raw).to_stack()

    return {factor: scaled(factor) for factor in (1.0, 0.5, 0.25)}


@pytest.mark.parametrize("model", ["oren-nayar", "oren-nayar-full", "fujii", "eon", "auto", "lambertian-robust",
                                   "lambertian"])
def test_the_exposure_does_not_decide_which_observations_count(exposures, model):
    """Old code: 0.10-0.27 deg at the worst pixel (a fixed 1/255 of full scale was dark), 5.1 deg
    for robust Lambertian; oren-nayar-full and EON, their images' scale taken as reflectance,
    0.98 and 2.10 deg. The official baseline uses every observation: no threshold to move."""
    reference = estimate_normals(exposures[1.0], model)
    for factor in (0.5, 0.25):
        scaled = estimate_normals(exposures[factor], model)
        assert np.array_equal(scaled.valid, reference.valid)
        difference = angular_error(scaled.normals, reference.normals, reference.valid)
        assert np.nanmax(difference) <= 0.05, factor


@pytest.mark.parametrize("model", [m for m in MODELS if m != "lambertian"])
def test_every_model_is_exactly_exposure_invariant_without_rounding(exposure_scene, model):
    """Float images scaled by powers of two (exact): nothing in any fit depends on the scale.
    Rounded to 16 bits the lobe models can differ at a pixel whose two starts nearly tie (one
    of 1600 here, 2.0 deg for lambertian+specular): that is the rounding, not the scale."""
    base = (exposure_scene.raw_images.astype(np.float64) / 65535.0).astype(np.float32)

    def fit(factor):
        stack = dataclasses.replace(exposure_scene, raw_images=base * np.float32(factor)).to_stack()
        return estimate_normals(stack, model)

    reference = fit(1.0)
    for factor in (0.5, 0.25):
        scaled = fit(factor)
        assert np.array_equal(scaled.valid, reference.valid)
        assert np.nanmax(angular_error(scaled.normals, reference.normals, reference.valid)) <= 1e-4, factor


@pytest.mark.parametrize("model", ["oren-nayar-full", "eon"])
def test_the_models_not_linear_in_albedo_fit_the_exposure(exposures, model):
    """Their multiple scattering grows with the square of the reflectance, so the images'
    scale is a parameter: EON on its own render finds it (1 at full exposure) and r = 0.7,
    and at x0.5 half of it; the albedo stays in image units."""
    whole = estimate_normals(exposures[1.0], model)
    half = estimate_normals(exposures[0.5], model)
    assert half.info["exposure"] == pytest.approx(0.5 * whole.info["exposure"], rel=2e-3)
    assert np.nanmedian(half.albedo / whole.albedo) == pytest.approx(0.5, rel=2e-3)
    if model == "eon":
        assert whole.info["exposure"] == pytest.approx(1.0, rel=2e-3)
        assert whole.info["roughness"] == pytest.approx(0.7, abs=1e-3)
        truth = angular_error(whole.normals, exposures[1.0].normals_gt, exposures[1.0].mask)
        assert np.nanmean(truth) <= 0.01


def test_the_bands_share_one_exposure(exposures):
    from photostereo.tiles import estimate_in_tiles

    reference = estimate_in_tiles(exposures[1.0], "eon", rows=10)
    quarter = estimate_in_tiles(exposures[0.25], "eon", rows=10)
    assert quarter.info["exposure"] == pytest.approx(0.25 * reference.info["exposure"], rel=2e-3)
    assert np.nanmax(angular_error(quarter.normals, reference.normals, reference.valid)) <= 0.05


def test_a_given_exposure_is_held_and_a_bad_one_refused(exposures):
    from photostereo.estimate.oren_nayar import fit_oren_nayar

    intensities, usable, start = lambertian_fit(exposures[1.0])
    lights = exposures[1.0].light_directions
    held = fit_oren_nayar(intensities, lights, usable, start.normals, start.albedo, model="eon", exposure=0.8)
    assert held.info["exposure"] == 0.8
    assert "exposure" not in fit_oren_nayar(intensities, lights, usable, start.normals, model="fujii").info
    for bad in (0.0, -1.0, np.inf, "bright", [1.0, 2.0]):
        with pytest.raises(PhotostereoError, match="^exposure: "):
            fit_oren_nayar(intensities, lights, usable, start.normals, start.albedo, model="eon", exposure=bad)


def test_the_per_pixel_roughness_prior_is_weighted_by_the_noise():
    """Near the view axis a pixel cannot tell its roughness; a prior weighted by the signal
    (the old rule) let it wander 0.16 rad (std) at 1% noise, one weighted by the noise holds
    it as at 0.1% noise."""
    stack = sy.render(sy.sphere((48, 48)), sy.cone_lights(32, 45, seed=11), model="oren-nayar", roughness=0.4,
                      albedo=0.7, noise=0.01).to_stack()
    est = estimate_normals(stack, "oren-nayar", roughness_mode="pixel")
    polar = np.degrees(np.arccos(stack.normals_gt[stack.mask][:, 2]))
    near = est.roughness[stack.mask][polar < 10]
    assert near.size > 20 and np.std(near) < 0.03
    assert evaluate_normals(est.normals, stack.normals_gt, stack.mask)["mean"] < 0.7


def test_the_bands_take_the_noise_model_along(noisy_blob):
    from photostereo.tiles import estimate_in_tiles

    whole = estimate_normals(noisy_blob, "oren-nayar")
    banded = estimate_in_tiles(noisy_blob, "oren-nayar", rows=12)
    assert banded.info["noise"]["dark_threshold"] == pytest.approx(whole.info["noise"]["dark_threshold"], rel=0.2)
    assert evaluate_normals(banded.normals, noisy_blob.normals_gt, noisy_blob.mask)["mean"] <= 1.0


@pytest.mark.parametrize("occluded, first_sd", [(0.4, 0.11), (0.5, 0.14)])
def test_the_noise_model_is_refined_past_shadows_at_the_noise_level(occluded, first_sd):
    """1% noise, a random share of the lit observations blacked out to the noise level: the
    first estimate (from the loader's flags, which count many of them lit) had an sd of
    ``first_sd``, its dark threshold threw away every observation below 0.35-0.57, and
    Oren-Nayar got 1.75 and 13.97 deg; refined, the sd is the true one and the fit holds."""
    from benchmarks.scenes import build_scene
    from benchmarks.stability import BASE
    from photostereo.estimate.lambertian import observation_noise

    stack = build_scene(BASE.with_(noise=0.01, occluded=occluded)).stack
    intensities, usable = masked_observations(stack)
    noise = observation_noise(intensities, stack.light_directions, usable, stack.mask)
    assert np.sqrt(noise.offset + noise.gain * 0.35) == pytest.approx(0.01, rel=0.25)
    first = fit_lambertian_robust(intensities, stack.light_directions, usable)
    unrefined = estimate_noise(intensities, usable, stack.light_directions, first.normals, first.albedo, stack.mask)
    assert np.sqrt(unrefined.offset) > 0.5 * first_sd  # the scene still fools the first estimate
    est = estimate_normals(stack, "oren-nayar")
    assert evaluate_normals(est.normals, stack.normals_gt, stack.mask)["mean"] <= 1.1
    assert est.info["roughness"] == pytest.approx(0.4, abs=0.01)


def test_the_compiled_passes_match_the_numpy_reference():
    """The numba kernels of estimate_noise against its NumPy code: the same differences (to
    rounding), and exactly the same bin centres and spreads, also with levels tied at the
    bin edges (broken by position, as a stable sort would)."""
    from photostereo import noise

    if noise._noise_kernels is None:
        pytest.skip("numba is not installed: the NumPy path is the only one")
    kernels = noise._noise_kernels
    stack = sy.render(sy.sphere((40, 40)), sy.cone_lights(24, 45, seed=1), noise=0.004, seed=3).to_stack()
    intensities, usable, fit = lambertian_fit(stack)
    lights = stack.light_directions
    normals, albedo = np.asarray(fit.normals, np.float64), np.asarray(fit.albedo, np.float64)
    left, middle, right = noise._runs(stack.mask)
    residual = np.empty(intensities.shape)
    kernels.residuals(np.ascontiguousarray(intensities), usable, lights, normals, albedo, residual)
    level, difference = kernels.second_differences(residual, lights, normals, albedo, left, middle, right)
    ref_level, ref_difference = noise._differences(intensities.astype(np.float64), usable, lights, normals, albedo,
                                                   left, middle, right)
    np.testing.assert_allclose(level, ref_level, rtol=1e-12)
    np.testing.assert_allclose(difference, ref_difference, rtol=0, atol=1e-14)
    tied = np.round(ref_level, 2) + 0.01  # many ties, some at the edges
    for values in (ref_level, tied):
        for parts in (16, 5, 1):
            edges = np.linspace(0, values.size, parts + 1).astype(np.int64)
            centres, spreads = kernels.bin_statistics(values, ref_difference, edges)
            ref_centres, ref_spreads = noise._bin_statistics(values, ref_difference, edges)
            np.testing.assert_array_equal(centres, ref_centres)
            np.testing.assert_array_equal(spreads, ref_spreads)


def test_estimates_that_share_their_work_arrays_are_those_of_fresh_ones():
    """The noise refinement's estimates write over each other's work arrays: the same model as
    a fresh estimate, for a larger, a smaller and an empty set after another, and the same
    bins (one and several, levels tied at the edges) from work arrays of another size."""
    from photostereo import noise

    if noise._noise_kernels is None:
        pytest.skip("numba is not installed: the NumPy path is the only one")
    stack = sy.render(sy.sphere((40, 40)), sy.cone_lights(24, 45, seed=1), noise=0.004, seed=3).to_stack()
    intensities, usable, fit = lambertian_fit(stack)
    lights, mask = stack.light_directions, stack.mask
    work: dict = {}
    for used in (usable, usable & (intensities > 0.3), usable, np.zeros_like(usable)):
        shared = noise._estimate_noise(intensities, used, lights, fit.normals, fit.albedo, mask, work=work)
        assert shared == estimate_noise(intensities, used, lights, fit.normals, fit.albedo, mask)
    rng = np.random.default_rng(2)
    for size, parts in ((5000, 16), (700, 5), (9000, 1), (3000, 16)):
        level = np.round(rng.uniform(0.01, 1.0, size), 2)  # many ties, some at the edges
        difference = rng.normal(0.0, 0.01, size)
        edges = np.linspace(0, size, parts + 1).astype(np.int64)
        reference = noise._bin_statistics(level, difference, edges)
        for result in (noise._noise_kernels.bin_statistics(level, difference, edges, work),
                       noise._noise_kernels.bin_statistics(level, difference, edges)):
            np.testing.assert_array_equal(result[0], reference[0])
            np.testing.assert_array_equal(result[1], reference[1])


def test_a_stack_below_the_cap_is_estimated_from_every_difference():
    """Below MAX_DIFFERENCES no run is left out: the same bits as an estimate of them all."""
    from photostereo.noise import MAX_DIFFERENCES

    stack = sy.render(sy.sphere((40, 40)), sy.cone_lights(24, 45, seed=1), noise=0.004, seed=3).to_stack()
    intensities, usable, fit = lambertian_fit(stack)
    args = (intensities, usable, stack.light_directions, fit.normals, fit.albedo, stack.mask)
    capped = estimate_noise(*args)
    assert capped == estimate_noise(*args, max_differences=None)
    assert 10000 < capped.observations < MAX_DIFFERENCES


def test_the_runs_are_thinned_evenly_above_the_cap():
    """Every s-th run along the rows and every s-th along the columns, s the fewest that bring
    lights x runs to the cap."""
    from photostereo import noise

    mask = sy.sphere((40, 40)).mask
    full = np.stack(noise._runs(mask))
    rows = int(np.sum(full[2] - full[1] == 1))  # the row runs come first, neighbours in a row
    for stride in (2, 5):
        thinned = np.stack(noise._runs(mask, 24, -(-24 * full.shape[1] // stride)))
        expected = np.concatenate([full[:, :rows][:, ::stride], full[:, rows:][:, ::stride]], axis=1)
        np.testing.assert_array_equal(thinned, expected)
    np.testing.assert_array_equal(np.stack(noise._runs(mask, 24, 24 * full.shape[1])), full)


def test_a_stack_just_above_the_cap_keeps_its_noise_model():
    """40 lights x 50,560 runs (2.02 million differences), just above MAX_DIFFERENCES: half of
    the runs give the noise sd at 0.5 within 1% and the dark threshold within 2% of all of them
    (0.02% and 0.03% here; both estimates' sd 0.6% off the true one)."""
    from photostereo.noise import MAX_DIFFERENCES

    surface = sy.bumps((160, 160), count=6, amplitude=8.0, width=14.0, seed=4)
    lights = sy.cone_lights(40, 40, seed=5)
    signal = radiance("lambertian", surface.normals[surface.mask], lights, 0.7, 0.0)
    offset, gain = 4e-6, 1e-4  # read noise 0.002, shot noise 0.01 at full scale
    observed = signal + np.random.default_rng(6).normal(0.0, 1.0, signal.shape) * np.sqrt(offset + gain * signal)
    usable = signal > 0.05
    fit = fit_lambertian_robust(observed, lights, usable)
    args = (observed, usable, lights, fit.normals, fit.albedo, surface.mask)
    thinned, every = estimate_noise(*args), estimate_noise(*args, max_differences=None)
    assert thinned.observations <= MAX_DIFFERENCES < every.observations
    assert thinned.observations == pytest.approx(every.observations / 2, rel=0.01)
    assert thinned.std(0.5) == pytest.approx(every.std(0.5), rel=0.01)
    assert thinned.dark_threshold() == pytest.approx(every.dark_threshold(), rel=0.02)
    assert every.std(0.5) == pytest.approx(np.sqrt(offset + 0.5 * gain), rel=0.05)


def test_the_refinement_refits_only_the_pixels_whose_set_changed():
    """observation_noise's refit copies the pixels whose lit set did not change: the same bits
    as fitting them all again (the compiled fit reads a pixel's own column alone), its valid
    flags, residuals and info too; so does the fit that estimate_normals starts from, refitted
    from the refinement's (from a light-major and a pixel-major set alike)."""
    from benchmarks.scenes import build_scene
    from benchmarks.stability import BASE
    from photostereo.estimate.lambertian import _counted_robust_fit, _refit

    stack = build_scene(BASE.with_(noise=0.01, occluded=0.4)).stack
    intensities, usable = masked_observations(stack)
    lights = stack.light_directions
    fit, counts = _counted_robust_fit(intensities, lights, usable)
    lit = usable & (intensities > 0.05)
    changed = np.any(lit != usable, axis=0)
    assert 0 < changed.sum() < changed.size  # some pixels keep their set, some do not
    for fitted, target in ((usable, lit), (np.ascontiguousarray(usable), lit), (lit, usable), (usable, usable)):
        start, start_counts = _counted_robust_fit(intensities, lights, fitted)
        refit, refit_counts = _refit(start, start_counts, fitted, intensities, lights, target)
        full, full_counts = _counted_robust_fit(intensities, lights, target)
        for name in ("normals", "albedo", "valid", "residual"):
            np.testing.assert_array_equal(getattr(refit, name), getattr(full, name))
        if full_counts is not None:
            np.testing.assert_array_equal(refit_counts, full_counts)
        assert list(refit.info) == list(full.info)  # the same keys in the same order
        assert {**refit.info, "seconds": 0} == {**full.info, "seconds": 0}
    assert {**fit.info, "seconds": 0} == {**fit_lambertian_robust(intensities, lights, usable).info, "seconds": 0}


def test_the_compiled_selection_matches_a_sort():
    """The radix selection behind the bins' medians and edges: any pair of ranks, with ties,
    negative values, signed zeros and more values than its final sort takes."""
    from photostereo import noise

    if noise._noise_kernels is None:
        pytest.skip("numba is not installed: the NumPy path is the only one")
    rng = np.random.default_rng(5)
    for values in (rng.normal(0.0, 1e-3, 5000), np.round(rng.normal(0.0, 1.0, 3000), 1),
                   np.concatenate([np.zeros(2000), -np.zeros(2000), rng.uniform(0.1, 0.2, 10)]),
                   rng.uniform(1.0, 2.0, 7)):
        ordered = np.sort(values)
        for low, high in ((0, 0), (values.size // 3, values.size // 2), (values.size - 1, values.size - 1)):
            pair = noise._noise_kernels._select_pair(values.copy(), low, high)
            assert pair == (ordered[low], ordered[high])


@pytest.mark.parametrize("model", ["oren-nayar", "fujii"])
def test_three_lights_leave_the_noise_unmeasured_and_shadows_dark(model):
    """With 3 lights every pixel's 3 parameters take all its observations: no residual
    measures the noise (``observations`` 0). Such a model once said "no noise" (threshold
    0), so a shadow's noise counted as light and pixels lit by 1 or 2 lights were valid,
    13 deg off; the loader's flags decide darkness instead."""
    surface = sy.sphere((48, 48))
    lights = sy.ring_lights(3, polar_deg=45.0)
    scene = sy.render(surface, lights, albedo=0.5, noise=0.001, seed=0)
    stack = scene.to_stack()
    estimate = estimate_normals(stack, model)
    assert estimate.info["noise"]["observations"] == 0
    inside = stack.mask
    lit = (scene.normals[inside] @ lights.T > 0).sum(axis=1)
    valid = estimate.valid[inside]
    assert valid[lit == 3].mean() > 0.95
    assert not valid[lit < 3].any()  # two unknowns of the normal left by two lit observations
    error = angular_error(estimate.normals, scene.normals, estimate.valid & inside)
    assert np.nanmax(error) < 3.0


def test_more_lights_keep_their_pixels_when_the_loader_calls_most_observations_dark():
    """A float stack at 0.008 of full scale: the loader's fixed 1/255 rule calls 88% of the
    observations dark and leaves no residual to measure the noise by; those flags are then
    no rule to fall back on (every pixel but 81 of 1020 would go)."""
    surface = sy.sphere((40, 40))
    scene = sy.render(surface, sy.cone_lights(12, 45), model="oren-nayar", roughness=0.4, albedo=0.6,
                      noise=0.002)
    floats = scene.raw_images.astype(np.float32) / np.float32(65535.0)
    stack = ImageStack.from_arrays(floats * np.float32(0.008), scene.light_directions, scene.mask)
    estimate = estimate_normals(stack, "oren-nayar")
    assert estimate.info["noise"]["observations"] == 0
    assert estimate.valid[scene.mask].all()
    assert evaluate_normals(estimate.normals, scene.normals, scene.mask)["mean"] < 0.5
