"""Diffuse + specular-lobe models: kernel against reference, lobe derivatives, a shiny sphere, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from photostereo import synthetic
from photostereo.errors import PhotostereoError, PhotostereoWarning
from photostereo.estimate import estimate_normals
from photostereo.estimate.specular import LOBE_ALPHAS, fit_specular, fit_specular_reference
from photostereo.reflectance import ggx_distribution, ggx_lobe, ggx_lobe_and_jacobian, radiance, retract
from photostereo.stack import ImageStack


def _shiny_sphere(shape=(40, 40), lights=None, lobe_weight=0.2, alpha=0.2, albedo=0.5, model="lambertian",
                  roughness=0.0, noise=0.0, seed=0):
    """Observations (K, P) of a sphere: a diffuse model plus a GGX lobe of width ``alpha``."""
    surface = synthetic.sphere(shape)
    lights = synthetic.cone_lights(40, 50.0, seed=1) if lights is None else lights
    normals = surface.normals[surface.mask]
    values = radiance(model, normals, lights, albedo, roughness) + lobe_weight * ggx_lobe(normals, lights, alpha)
    values += np.random.default_rng(seed).normal(0.0, noise, values.shape)
    return surface, lights, normals, values


def _degrees(a, b):
    return np.degrees(np.arccos(np.clip(np.einsum("pc,pc->p", a, b), -1.0, 1.0)))


def test_ggx_distribution_derivative_matches_finite_differences():
    cos_h = np.linspace(0.05, 1.0, 40)
    step = 1e-6
    for alpha in (0.1, 0.3, 0.7):
        d, dd = ggx_distribution(cos_h, alpha)
        numeric = (ggx_distribution(cos_h + step, alpha)[0] - ggx_distribution(cos_h - step, alpha)[0]) / (2 * step)
        np.testing.assert_allclose(dd, numeric, rtol=1e-5, atol=1e-6 * np.abs(d).max())


def test_lobe_normal_derivatives_match_finite_differences():
    rng = np.random.default_rng(3)
    normals = rng.normal(size=(30, 3))
    normals[:, 2] = np.abs(normals[:, 2]) + 0.3
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    lights = synthetic.cone_lights(12, 50.0, seed=2)
    step = 1e-6
    for alpha in LOBE_ALPHAS:
        value, d_normal = ggx_lobe_and_jacobian(normals, lights, alpha)
        np.testing.assert_array_equal(value, ggx_lobe(normals, lights, alpha))
        for j in range(2):
            delta = np.zeros((len(normals), 2))
            delta[:, j] = step
            numeric = (ggx_lobe(retract(normals, delta), lights, alpha)
                       - ggx_lobe(retract(normals, -delta), lights, alpha)) / (2 * step)
            np.testing.assert_allclose(d_normal[..., j], numeric, rtol=1e-5, atol=1e-6 * np.abs(value).max())


def test_compiled_fit_matches_numpy_reference():
    _, lights, normals, values = _shiny_sphere((24, 24), noise=0.002)
    usable = values > 0.01
    # Two starts per pixel: the true normal tilted two ways, so the fits have work to do.
    starts = np.stack([retract(normals, np.full((len(normals), 2), 0.1)),
                       retract(normals, np.full((len(normals), 2), -0.15))])
    picked = slice(0, None, 9)
    fast, fast_lobes, fast_scale = fit_specular(values[:, picked], lights, usable[:, picked], starts[:, picked])
    slow, slow_lobes, slow_scale = fit_specular_reference(values[:, picked], lights, usable[:, picked],
                                                          starts[:, picked])
    assert fast.valid.all() and slow.valid.all()
    np.testing.assert_allclose(fast.normals, slow.normals, atol=1e-5)
    np.testing.assert_allclose(fast.albedo, slow.albedo, rtol=1e-4)
    np.testing.assert_allclose(fast_lobes, slow_lobes, atol=1e-3 * fast_lobes.max())
    np.testing.assert_allclose(fast_scale, slow_scale, rtol=1e-3)


def _stack(surface, lights, values):
    images = np.zeros((len(lights),) + surface.mask.shape)
    images[:, surface.mask] = np.clip(values, 0.0, 1.0)
    return ImageStack.from_arrays(images.astype(np.float32), lights, mask=surface.mask)


def test_lobe_model_recovers_a_shiny_sphere_that_robust_lambertian_misses():
    surface, lights, normals, values = _shiny_sphere(noise=0.001)
    stack = _stack(surface, lights, values)
    robust = estimate_normals(stack, "lambertian-robust")
    shiny = estimate_normals(stack, "lambertian+specular")
    robust_error = np.nanmean(_degrees(robust.normals[surface.mask], normals))
    shiny_error = np.nanmean(_degrees(shiny.normals[surface.mask], normals))
    assert robust_error > 1.5
    assert shiny_error < 0.5
    assert shiny.specular.shape == surface.mask.shape + (len(LOBE_ALPHAS),)
    assert np.nanmax(shiny.specular) > 0.0
    # The albedo is the diffuse one, with the highlights taken off.
    assert np.nanmedian(np.abs(shiny.albedo[surface.mask][:, 0] - 0.5)) < 0.01


def test_fujii_specular_fits_the_roughness_on_the_diffuse_light():
    surface, lights, normals, values = _shiny_sphere(model="fujii", roughness=0.6, noise=0.001)
    est = estimate_normals(_stack(surface, lights, values), "fujii+specular")
    assert abs(est.info["roughness"] - 0.6) < 0.1
    assert est.info["roughness_evidence"]["admitted"]
    assert np.nanmean(_degrees(est.normals[surface.mask], normals)) < 1.0


@pytest.mark.realdata
def test_a_diffuse_roughness_that_is_no_evidence_leaves_the_lambertian_lobe_fit():
    """DiLiGenT's ball crop: Fujii's r on the diffuse light (0.025) explains nothing of the
    misfit, and with it the normals were 2.77 deg against Lambertian + lobes' 2.39. Declined,
    the fit is the Lambertian + specular one, bit for bit."""
    from tests.conftest import data_root
    from photostereo.io import load_stack

    folder = data_root() / "DiLiGenT" / "pmsData_crop" / "ballPNG"
    if not folder.is_dir():
        pytest.skip(f"DiLiGenT crops not found under {folder.parent}")
    stack = load_stack(folder)
    rough = estimate_normals(stack, "fujii+specular")
    lambertian = estimate_normals(stack, "lambertian+specular")
    evidence = rough.info["roughness_evidence"]
    assert not evidence["admitted"] and evidence["fitted_roughness"] > 0 and rough.info["roughness"] == 0.0
    assert "not evidence of roughness" in evidence["summary"]
    assert np.array_equal(rough.normals, lambertian.normals, equal_nan=True)
    kept = estimate_normals(stack, "fujii+specular", roughness_evidence=False)
    assert kept.info["roughness"] == pytest.approx(evidence["fitted_roughness"])
    truth = stack.normals_gt[stack.mask]
    assert (np.nanmean(_degrees(kept.normals[stack.mask], truth))
            > np.nanmean(_degrees(rough.normals[stack.mask], truth)) + 0.2)


def test_unknown_model_is_a_one_line_error():
    surface, lights, _, values = _shiny_sphere((12, 12))
    with pytest.raises(PhotostereoError, match=r"^model: .*phong\+specular") as caught:
        estimate_normals(_stack(surface, lights, values), "phong+specular")
    assert "\n" not in str(caught.value)


def test_too_few_lights_is_a_one_line_error():
    lights = synthetic.ring_lights(4, 40.0)
    surface, lights, _, values = _shiny_sphere((12, 12), lights=lights)
    with pytest.raises(PhotostereoError, match=r"^lights: lambertian\+specular needs at least 5 lights.*got 4$"):
        estimate_normals(_stack(surface, lights, values), "lambertian+specular")


def test_the_fit_is_the_same_on_identical_input_when_starts_coincide():
    """Two of the three starts within a degree: the skipped one's unset state must never win
    (under fastmath an ``inf`` marker was dropped and NaN normals came back now and then)."""
    from photostereo.estimate.lambertian import fit_lambertian_robust
    from photostereo.estimate.specular import fit_specular, lobe_light, specular_starts

    lights = synthetic.cone_lights(20, 45.0, seed=3)
    truth = np.array([[0.0, 0.0, 1.0], [0.3, 0.1, 0.95], [-0.4, 0.2, 0.89]])
    truth /= np.linalg.norm(truth, axis=1, keepdims=True)
    y = 0.5 * np.maximum(lights @ truth.T, 0) + lobe_light(truth, lights,
                                                            np.array([[0.0, 0.05], [0.004, 0.0], [0.0, 0.0]]))
    y = y + np.random.default_rng(0).normal(0, 0.002, y.shape)
    usable = np.ones(y.shape, bool)
    starts = specular_starts(y, usable, lights, fit_lambertian_robust(y, lights, usable))
    runs = [fit_specular(y, lights, usable, starts, floor=1 / 255)[0].normals for _ in range(30)]
    assert np.isfinite(runs[0]).all()
    assert all(np.array_equal(run, runs[0]) for run in runs[1:])


@pytest.mark.parametrize("model", ["lambertian+specular", "auto"])
def test_the_fallback_rule_does_not_depend_on_the_intensities_units(model):
    """The same raw images with every light intensity at 1 and at 10 (another unit): the diffuse
    albedo is a tenth, the fallback pixels and the normals the same. The rule measured the divided
    albedo against 1/255 alone, so at 10 a glossy patch of albedo 0.02 (read at up to 5/255 of full
    scale) fell back to robust Lambertian, its normals bent by the highlights (``auto`` fits the
    lobes here: trimming predicts held-out lights better)."""
    from photostereo.io import build_stack

    surface = synthetic.sphere((32, 32))
    lights = synthetic.cone_lights(40, 50.0, seed=1)
    albedo = np.full(surface.mask.shape, 0.5)
    albedo[8:24, 8:24] = 0.02
    normals = surface.normals[surface.mask]
    values = (radiance("lambertian", normals, lights, albedo[surface.mask], 0.0)
              + 0.1 * albedo[surface.mask] * ggx_lobe(normals, lights, 0.2))
    values += np.random.default_rng(4).normal(0.0, 0.0005, values.shape)
    images = np.zeros((len(lights),) + surface.mask.shape + (1,))
    images[:, surface.mask, 0] = values
    raw = np.round(np.clip(images, 0.0, 1.0) * 65535).astype(np.uint16)
    estimates = [estimate_normals(build_stack(list(raw), lights, np.full((len(lights), 1), unit), surface.mask),
                                  model) for unit in (1.0, 10.0)]
    assert [est.info["model"] for est in estimates] == ["lambertian+specular"] * 2
    fallbacks = [est.info["specular"]["fallback_pixels"] for est in estimates]
    assert fallbacks[0] == fallbacks[1]
    assert np.array_equal(estimates[0].valid, estimates[1].valid)
    assert np.allclose(estimates[0].normals, estimates[1].normals, atol=1e-4, equal_nan=True)
    patch = np.zeros(surface.mask.shape, bool)
    patch[12:20, 12:20] = True  # the dim patch's middle, lit by most lights
    assert np.nanmean(_degrees(estimates[1].normals[patch], surface.normals[patch])) < 1.0


def test_coloured_highlights_leave_no_negative_albedo_and_say_so():
    # A metal's highlights take its colour: here strong in red, faint in blue, on a surface
    # whose blue diffuse albedo is small. The grey-fitted lobe light, taken off every channel,
    # is more than the blue channel holds where the highlight is.
    surface = synthetic.sphere((40, 40))
    lights = synthetic.cone_lights(40, 50.0, seed=1)
    normals = surface.normals[surface.mask]
    diffuse = np.maximum(lights @ normals.T, 0.0)
    lobe = 0.2 * ggx_lobe(normals, lights, 0.2)
    albedo, highlight = np.array([0.5, 0.35, 0.02]), np.array([1.6, 0.8, 0.05])
    colour = diffuse[..., None] * albedo + lobe[..., None] * highlight
    images = np.zeros((len(lights),) + surface.mask.shape + (3,))
    images[:, surface.mask] = np.clip(colour, 0.0, 1.0)
    stack = ImageStack.from_arrays(images.astype(np.float32), lights, mask=surface.mask)
    with pytest.warns(PhotostereoWarning, match="below 0 once the highlights"):
        est = estimate_normals(stack, "lambertian+specular")
    valid = est.valid & surface.mask
    assert np.nanmin(est.albedo[valid]) >= 0.0
    record = est.info["specular"]["negative_albedo_clamped"]
    assert record["pixels"] > 0.01 * valid.sum() and record["channels"][2] == record["pixels"]
    assert record["channels"][0] == 0
    median = np.median(est.albedo[valid], axis=0)
    assert np.allclose(median[:2], albedo[:2], atol=0.02) and 0.0 < median[2] < albedo[2]
