"""Tests of the rough-diffuse solver: accuracy on synthetic renders, agreement with a
per-pixel scipy reference, roughness modes, conditioning, uncertainty and bad input."""

import numpy as np
import pytest
from scipy.optimize import least_squares

from photostereo.errors import PhotostereoError
from photostereo.estimate import oren_nayar as on
from photostereo.estimate.lambertian import fit_lambertian, fit_lambertian_robust
from photostereo.estimate.oren_nayar import fit_oren_nayar
from photostereo.reflectance import LINEAR_IN_ALBEDO, MODELS, radiance
from photostereo.synthetic import bumps, cast_shadow_masks, grid_lights, textured_albedo

LIGHTS = grid_lights()  # 96 DiLiGenT-like lights, 12 x 8 in a 42 degree cone
NOISE = 0.001  # 0.1 % of full scale
DARK = 0.002  # observations below this are "dark" (as a loader would flag them)


def sphere_normals(count, max_polar_deg=84.0, seed=0):
    """Normals of a sphere seen by an orthographic camera, sampled evenly over the disc."""
    rng = np.random.default_rng(seed)
    radius = np.sin(np.radians(max_polar_deg))
    xy = rng.uniform(-radius, radius, (4 * count, 2))
    xy = xy[np.hypot(xy[:, 0], xy[:, 1]) < radius][:count]
    return np.column_stack([xy, np.sqrt(1.0 - (xy**2).sum(axis=1))])


def observe(model, normals, albedo, roughness, lights=LIGHTS, noise=NOISE, seed=1):
    """Render, add noise, quantise to 16 bits; return (intensities, usable)."""
    signal = radiance(model, normals, lights, albedo, roughness)
    rng = np.random.default_rng(seed)
    values = np.clip(np.round((signal + rng.normal(0.0, noise, signal.shape)) * 65535), 0, 65535) / 65535
    return values.astype(np.float32), values > DARK


def angular_error_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0)))


def fit(model, intensities, usable, **kwargs):
    start = fit_lambertian_robust(intensities, LIGHTS, usable)
    init = np.where(start.valid[:, None], start.normals, [0.0, 0.0, 1.0])
    return start, fit_oren_nayar(intensities, LIGHTS, usable, init, start.albedo, model=model, **kwargs)


# ------------------------------------------------------------------ accuracy targets


@pytest.mark.parametrize("sigma", [0.2, 0.4, 0.6, 0.8])
def test_qualitative_fit_meets_the_accuracy_target(sigma):
    normals = sphere_normals(1500)
    intensities, usable = observe("oren-nayar", normals, 0.75, sigma)
    start, result = fit("oren-nayar", intensities, usable)
    lambert_error = angular_error_deg(start.normals, normals).mean()
    error = angular_error_deg(result.normals, normals)
    assert lambert_error > 1.5  # Lambertian least squares is off by degrees
    assert error.mean() <= 0.1
    assert abs(result.info["roughness"] - sigma) <= 0.01
    assert result.valid.all() and result.converged.mean() > 0.99
    np.testing.assert_allclose(result.roughness, result.info["roughness"])
    assert result.info["roughness_unit"] == "sigma_rad"


def test_cast_shadows_and_textured_albedo():
    surface = bumps((72, 72), count=6, amplitude=40.0, width=10.0)
    mask = surface.mask
    normals = surface.normals[mask]
    albedo = textured_albedo(mask.shape, channels=1, seed=2)[..., 0][mask]
    signal = radiance("oren-nayar", normals, LIGHTS, albedo, 0.5)
    cast = cast_shadow_masks(surface.height, LIGHTS, mask)[:, mask]
    assert cast.mean() > 0.01  # the scene does cast shadows
    signal[cast] = 0.0
    rng = np.random.default_rng(4)
    values = np.clip(np.round((signal + rng.normal(0, NOISE, signal.shape)) * 65535), 0, 65535) / 65535
    usable = values > DARK
    start, result = fit("oren-nayar", values, usable)
    error = angular_error_deg(result.normals, normals)
    ok = result.valid
    assert error[ok].mean() <= 0.3
    assert angular_error_deg(start.normals, normals)[ok].mean() > 1.0
    assert abs(result.info["roughness"] - 0.5) <= 0.01
    # albedo is recovered where the texture varies
    assert np.median(np.abs(result.albedo[ok] - albedo[ok])) < 0.01


@pytest.mark.parametrize("model, roughness", [("oren-nayar-full", 0.5), ("fujii", 0.6), ("eon", 0.7)])
def test_each_model_fitted_to_its_own_renders(model, roughness):
    normals = sphere_normals(1200, seed=3)
    intensities, usable = observe(model, normals, 0.6, roughness)
    start, result = fit(model, intensities, usable)
    assert angular_error_deg(result.normals, normals).mean() <= 0.1
    assert abs(result.info["roughness"] - roughness) <= 0.01
    assert angular_error_deg(start.normals, normals).mean() > 0.5


def test_a_model_fitted_to_another_models_renders_still_beats_lambertian():
    normals = sphere_normals(1200, seed=5)
    intensities, usable = observe("oren-nayar-full", normals, 0.6, 0.5)
    start, result = fit("oren-nayar", intensities, usable)
    lambert = angular_error_deg(start.normals, normals).mean()
    rough = angular_error_deg(result.normals, normals).mean()
    assert rough < 0.5 * lambert


@pytest.mark.parametrize("mode", ["scene", "pixel"])
def test_a_fit_started_at_sigma_zero_reaches_the_truth(mode):
    """sigma = 0 is not stationary for the solver (it fits sigma^2): no trap at the start."""
    normals = sphere_normals(1500)
    intensities, usable = observe("oren-nayar", normals, 0.75, 0.4)
    _, result = fit("oren-nayar", intensities, usable, roughness_init=0.0, roughness_mode=mode)
    assert angular_error_deg(result.normals, normals).mean() <= 0.1
    assert abs(result.info["roughness"] - 0.4) <= 0.01
    assert result.converged.mean() > 0.99


def test_a_scene_sigma_of_zero_does_not_freeze_the_per_pixel_fit():
    normals = sphere_normals(800, max_polar_deg=75, seed=15)
    intensities, usable = observe("oren-nayar", normals, 0.75, 0.4)
    _, result = fit("oren-nayar", intensities, usable, roughness_mode="pixel", roughness_init=0.0,
                    roughness_fixed=True, roughness_prior=1e-8)
    tilted = np.degrees(np.arccos(normals[:, 2])) > 30
    assert abs(np.median(result.roughness[tilted]) - 0.4) < 0.02
    assert angular_error_deg(result.normals, normals).mean() <= 0.2


def test_rough_fit_of_a_lambertian_render_is_never_worse_than_lambertian():
    """With 5 lights and 2% noise the joint stage can move a pixel into another basin;
    per-pixel step acceptance and the second start of stage 2 keep every pixel at
    least as good as the Lambertian fit from the same start (sigma-hat = 0 makes the
    two models one)."""
    from photostereo import synthetic as sy

    lights = sy.cone_lights(5, 45, seed=0)
    stack = sy.render(sy.sphere((40, 40)), lights, noise=0.02, seed=0).to_stack()
    intensities = stack.grey()[:, stack.mask]
    usable = stack.valid_observations()[:, stack.mask]
    start = fit_lambertian_robust(intensities, lights, usable)
    init = np.where(start.valid[:, None], start.normals, [0.0, 0.0, 1.0])
    lambert = fit_oren_nayar(intensities, lights, usable, init, model="lambertian")
    rough = fit_oren_nayar(intensities, lights, usable, init, model="oren-nayar")
    ok = start.valid & lambert.valid & rough.valid
    assert rough.info["roughness"] < 0.05
    rss_l = (lambert.residual[ok] ** 2) * usable[:, ok].sum(axis=0)
    rss_r = (rough.residual[ok] ** 2) * usable[:, ok].sum(axis=0)
    assert rss_r.sum() <= rss_l.sum() * (1 + 1e-6)
    assert np.max(rss_r - rss_l) <= 1e-6


# ------------------------------------------------------------------ roughness modes


def test_region_mode_recovers_one_roughness_per_region():
    normals = sphere_normals(2000, seed=6)
    regions = (normals[:, 0] > 0).astype(np.int64) * 3  # labels 0 and 3
    sigma = np.where(regions == 0, 0.3, 0.7)
    intensities, usable = observe("oren-nayar", normals, 0.7, sigma)
    _, result = fit("oren-nayar", intensities, usable, roughness_mode="region", regions=regions)
    assert set(result.info["roughness"]) == {0, 3}
    assert abs(result.info["roughness"][0] - 0.3) <= 0.01
    assert abs(result.info["roughness"][3] - 0.7) <= 0.01
    np.testing.assert_allclose(result.roughness[regions == 3], result.info["roughness"][3])
    assert angular_error_deg(result.normals, normals).mean() <= 0.1


def test_pixel_mode_maps_roughness_and_holds_it_near_the_view_axis():
    normals = sphere_normals(1500, seed=7)
    normals = np.vstack([normals, [[0.0, 0.0, 1.0]], [[0.02, 0.0, np.sqrt(1 - 0.02**2)]]])
    sigma = np.where(normals[:, 1] > 0, 0.35, 0.55)
    intensities, usable = observe("oren-nayar", normals, 0.7, sigma)
    _, result = fit("oren-nayar", intensities, usable, roughness_mode="pixel")
    polar = np.degrees(np.arccos(normals[:, 2]))
    tilted = polar > 30
    assert np.median(np.abs(result.roughness[tilted] - sigma[tilted])) < 0.02  # one pixel's worth
    for value in (0.35, 0.55):
        assert abs(np.mean(result.roughness[tilted & (sigma == value)]) - value) < 0.005
    assert angular_error_deg(result.normals, normals).mean() <= 0.15
    # near the view axis sigma is unidentifiable: the prior holds it at the scene value
    near = polar < 3
    assert near.sum() >= 2
    assert np.all(np.abs(result.roughness[near] - result.info["roughness"]) < 0.05)
    assert result.info["condition"]["fraction_above_1e4"] > 0


def test_conditioning_is_poor_only_near_the_view_axis():
    normals = np.array([[0.0, 0.0, 1.0], [np.sin(0.03), 0.0, np.cos(0.03)], [0.6, 0.0, 0.8], [0.0, -0.7, 0.714]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    intensities, usable = observe("oren-nayar", normals, 0.7, 0.5, noise=0.0)
    obs = np.where(usable, intensities, 0.0).T.astype(np.float64)
    cond = on._condition_numbers("oren-nayar", obs, usable.T.copy(), LIGHTS, normals, np.full(4, 0.7),
                                 np.full(4, 0.5))
    assert cond[0] > 1e4 and cond[1] > 1e4  # on the axis and 1.7 degrees off it
    assert cond[2] < 1e3 and cond[3] < 1e3


def test_conditioning_at_zero_roughness_is_judged_in_the_fitted_parameter():
    # A matte (sigma = 0) scene: in sigma^2 the roughness column is alive at 0, in sigma it
    # vanishes, which reported every pixel of most real stacks as unidentifiable (median 1e299).
    normals = sphere_normals(800, seed=3)
    intensities, usable = observe("oren-nayar", normals, 0.7, 0.0)
    _, result = fit("oren-nayar", intensities, usable)
    assert result.info["roughness"] < 0.05
    assert result.info["condition"]["median"] < 1e3
    assert result.info["condition"]["fraction_above_1e4"] < 0.05
    tilted = normals[normals[:, 2] < 0.8][:5]
    obs, use = observe("oren-nayar", tilted, 0.7, 0.0, noise=0.0)
    args = (np.where(use, obs, 0.0).T.astype(np.float64), use.T.copy(), LIGHTS, tilted, np.full(len(tilted), 0.7),
            np.zeros(len(tilted)))
    assert np.all(on._condition_numbers("oren-nayar", *args, squared=True) < 1e3)
    assert np.all(on._condition_numbers("oren-nayar", *args) > 1e12)  # sigma's column is zero there


# ------------------------------------------------------------------ the slow reference


def gradient_normal(p, q):
    n = np.array([-p, -q, 1.0])
    return n / np.linalg.norm(n)


def reference_pixel(model, y, used, sigma, start, albedo0, prior=None, exposure=1.0):
    """One pixel by scipy least_squares over (p, q, albedo[, sigma]) with a numeric Jacobian;
    ``y = exposure * radiance(albedo / exposure)`` (albedo in image units)."""
    lights = LIGHTS[used]
    obs = y[used].astype(np.float64)

    def residuals(x):
        n = gradient_normal(x[0], x[1])[None]
        s = x[3] if prior is not None else sigma
        res = exposure * radiance(model, n, lights, x[2] / exposure, s)[:, 0] - obs
        if prior is not None:  # on the solver's parameter: sigma^2 for the Oren-Nayar models
            power = 2 if model in on.SQUARED_ROUGHNESS else 1
            res = np.append(res, np.sqrt(prior[1]) * (x[3] ** power - prior[0] ** power))
        return res

    x0 = [-start[0] / start[2], -start[1] / start[2], albedo0] + ([sigma] if prior is not None else [])
    lower = [-np.inf, -np.inf, 0.0] + ([0.0] if prior is not None else [])
    upper = [np.inf, np.inf, np.inf] + ([np.pi / 2] if prior is not None else [])
    sol = least_squares(residuals, x0, bounds=(lower, upper), xtol=1e-14, ftol=1e-14, gtol=1e-14)
    return gradient_normal(sol.x[0], sol.x[1]), sol.x[2], (sol.x[3] if prior is not None else sigma)


@pytest.mark.parametrize("model", ["oren-nayar", "eon"])
def test_fast_solver_agrees_with_the_per_pixel_reference(model):
    normals = sphere_normals(60, max_polar_deg=70, seed=8)
    intensities, usable = observe(model, normals, 0.6, 0.5)
    _, result = fit(model, intensities, usable, sample_pixels=None)
    sigma, exposure = result.info["roughness"], result.info.get("exposure", 1.0)
    for p in range(0, 60, 6):
        n_ref, a_ref, _ = reference_pixel(model, intensities[:, p], usable[:, p], sigma, normals[p], 0.6,
                                          exposure=exposure)
        assert angular_error_deg(result.normals[p:p + 1], n_ref[None])[0] < 1e-4
        assert result.albedo[p] == pytest.approx(a_ref, rel=1e-6)


def test_pixel_mode_agrees_with_the_per_pixel_reference_with_its_prior():
    normals = sphere_normals(40, max_polar_deg=70, seed=9)
    intensities, usable = observe("oren-nayar", normals, 0.6, 0.45)
    _, result = fit("oren-nayar", intensities, usable, roughness_mode="pixel", roughness_prior=1e-3,
                    sample_pixels=None)
    center = result.info["roughness"]
    for p in range(0, 40, 5):
        y = intensities[:, p].astype(np.float64)
        weight = 1e-3 * np.sum(y[usable[:, p]] ** 2)
        n_ref, _, s_ref = reference_pixel("oren-nayar", intensities[:, p], usable[:, p], center, normals[p],
                                          0.6, prior=(center, weight))
        assert angular_error_deg(result.normals[p:p + 1], n_ref[None])[0] < 1e-3
        assert result.roughness[p] == pytest.approx(s_ref, abs=1e-5)


def test_scene_roughness_agrees_with_a_joint_reference():
    """The shared sigma against scipy on all parameters of 12 pixels at once."""
    normals = sphere_normals(12, max_polar_deg=70, seed=10)
    intensities, usable = observe("oren-nayar", normals, 0.6, 0.4)
    start, result = fit("oren-nayar", intensities, usable, sample_pixels=None)
    w = usable.astype(np.float64)
    y = np.where(usable, intensities, 0.0)

    def residuals(x):
        n = np.array([gradient_normal(x[1 + 3 * i], x[2 + 3 * i]) for i in range(12)])
        model = radiance("oren-nayar", n, LIGHTS, x[3::3], x[0])
        return ((model - y) * w).ravel()

    x0 = [0.3]
    for i in range(12):
        x0 += [-start.normals[i, 0] / start.normals[i, 2], -start.normals[i, 1] / start.normals[i, 2],
               start.albedo[i]]
    sol = least_squares(residuals, x0, jac="3-point", xtol=1e-12, ftol=1e-12, gtol=1e-12)
    assert result.info["roughness"] == pytest.approx(sol.x[0], abs=1e-5)


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("with_roughness", [False, True])
def test_compiled_normal_equations_match_the_numpy_twin(model, with_roughness):
    if on._kernels is None:
        pytest.skip("numba is not installed: the NumPy path is the only one")
    rng = np.random.default_rng(11)
    normals = sphere_normals(80, seed=11)
    intensities, usable = observe(model, normals, 0.6, 0.4)
    obs = np.where(usable, intensities, 0.0).T.astype(np.float64)
    used = np.ascontiguousarray(usable.T)
    moved = normals + rng.normal(0, 0.03, normals.shape)
    moved /= np.linalg.norm(moved, axis=1, keepdims=True)
    albedo = rng.uniform(0.4, 0.8, 80)
    rough = rng.uniform(0.2, 0.6, 80)
    cases = [(p, False) for p in ([True, False] if LINEAR_IN_ALBEDO[model] else [False])]
    if model in on.SQUARED_ROUGHNESS:  # the solver's parameter sigma^2, also at sigma = 0
        rough = np.where(np.arange(80) % 4 == 0, 0.0, rough)
        cases += [(p, True) for p, _ in cases]
    for project, squared in cases:
        args = (model, obs, used, LIGHTS, moved, albedo, rough, with_roughness, project, squared)
        fast, slow = on._equations(*args), on._equations_numpy(*args)
        scale = np.abs(slow.hessian).max()
        np.testing.assert_allclose(fast.hessian, slow.hessian, rtol=1e-9, atol=1e-11 * scale)
        np.testing.assert_allclose(fast.gradient, slow.gradient, rtol=1e-8, atol=1e-11 * scale)
        np.testing.assert_allclose(fast.cost, slow.cost, rtol=1e-8, atol=1e-12)
        np.testing.assert_allclose(fast.albedo, slow.albedo, rtol=1e-12)


# ------------------------------------------------------------------ uncertainty, validity, input


def test_uncertainty_matches_the_observed_error():
    normals = sphere_normals(1500, max_polar_deg=60, seed=12)
    intensities, usable = observe("oren-nayar", normals, 0.7, 0.5, noise=0.004)
    _, result = fit("oren-nayar", intensities, usable)
    error = angular_error_deg(result.normals, normals)
    # the angular error of a 2-D Gaussian with per-axis s.d. u/sqrt(2) has RMS u
    ratio = np.sqrt(np.mean(error**2)) / np.sqrt(np.mean(result.uncertainty**2))
    assert 0.7 < ratio < 1.4


def test_pixels_with_too_few_observations_are_invalid_not_nan():
    normals = sphere_normals(50, seed=13)
    intensities, usable = observe("oren-nayar", normals, 0.7, 0.4)
    usable[:, :3] = False
    usable[:94, 3] = False  # two usable observations
    usable[:93, 4] = False  # three
    init = np.tile([0.0, 0.0, 1.0], (50, 1))
    init[5] = np.nan  # a NaN start is replaced, not propagated
    result = fit_oren_nayar(intensities, LIGHTS, usable, init)
    assert not result.valid[:4].any() and result.valid[4:].all()
    assert np.isnan(result.normals[:4]).all()
    assert np.isfinite(result.normals[4:]).all() and np.isfinite(result.uncertainty[4:]).all()
    assert angular_error_deg(result.normals[5:6], normals[5:6])[0] < 0.5
    assert result.info["invalid_pixels"] == 4


def test_one_pixel_and_lambertian_model():
    normal = np.array([[0.3, -0.2, np.sqrt(1 - 0.13)]])
    intensities, usable = observe("lambertian", normal, 0.7, 0.0, noise=0.0)
    result = fit_oren_nayar(intensities, LIGHTS, usable, np.array([[0.0, 0.0, 1.0]]), model="lambertian")
    assert result.roughness is None and result.info["roughness_unit"] is None
    assert angular_error_deg(result.normals, normal)[0] < 0.01
    assert result.albedo[0] == pytest.approx(0.7, abs=1e-4)


def test_no_valid_pixel_at_all():
    result = fit_oren_nayar(np.zeros((96, 3)), LIGHTS, np.zeros((96, 3), bool), np.tile([0.0, 0, 1], (3, 1)))
    assert not result.valid.any() and np.isnan(result.normals).all()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(model="phong"), "model"),
        (dict(roughness_mode="tile"), "roughness_mode"),
        (dict(roughness_mode="region"), "regions"),
        (dict(roughness_mode="region", regions=np.array([0, -1, 0, 0])), "regions"),
        (dict(roughness_mode="region", regions=np.zeros(3, int)), "regions"),
        (dict(model="fujii", roughness_init=2.0), "roughness_init"),
        (dict(init_normals=np.zeros((4, 2))), "init_normals"),
        (dict(valid=np.ones((95, 4), bool)), "valid"),
        (dict(lights=LIGHTS[:, :2]), "lights"),
    ],
)
def test_bad_input_raises_a_named_error(kwargs, message):
    args = dict(intensities=np.full((96, 4), 0.5), lights=LIGHTS, valid=np.ones((96, 4), bool),
                init_normals=np.tile([0.0, 0.0, 1.0], (4, 1)))
    args.update(kwargs)
    with pytest.raises(PhotostereoError, match=message):
        fit_oren_nayar(**args)


def test_lambertian_least_squares_is_biased_on_rough_renders():
    """The premise of the issue: noise-free QON renders bias Lambertian least squares by degrees."""
    normals = sphere_normals(2000, max_polar_deg=80, seed=14)
    for sigma, low in ((0.2, 1.5), (0.4, 4.0), (0.6, 5.5)):
        intensities = radiance("oren-nayar", normals, LIGHTS, 0.7, sigma)
        assert angular_error_deg(fit_lambertian(intensities, LIGHTS).normals, normals).mean() > low


def test_fixed_roughness_is_used_as_given_and_matches_the_fitted_fit():
    from photostereo import synthetic as sy
    from photostereo.estimate import estimate_normals

    stack = sy.render(sy.sphere((40, 40)), sy.grid_lights(8, 6), model="oren-nayar", roughness=0.45,
                      albedo=0.6, noise=0.0005, seed=2).to_stack()
    est = estimate_normals(stack, "lambertian-robust")
    obs = stack.grey()[:, stack.mask]
    usable = stack.valid_observations()[:, stack.mask]
    init = np.nan_to_num(est.normals[stack.mask], nan=0.0)
    fitted = fit_oren_nayar(obs, stack.light_directions, usable, init, model="oren-nayar")
    fixed = fit_oren_nayar(obs, stack.light_directions, usable, init, model="oren-nayar",
                           roughness_init=fitted.info["roughness"], roughness_fixed=True)
    assert fixed.info["roughness"] == fitted.info["roughness"]
    assert fixed.info["roughness_iterations"] == 0
    assert np.nanmax(np.abs(fixed.normals - fitted.normals)) < 1e-4  # the sample started elsewhere
    other = fit_oren_nayar(obs, stack.light_directions, usable, init, model="oren-nayar",
                           roughness_init=0.1, roughness_fixed=True)
    assert np.all(other.roughness[other.valid] == 0.1)
    with pytest.raises(PhotostereoError, match="roughness_fixed"):
        fit_oren_nayar(obs, stack.light_directions, usable, init, roughness_fixed=True)


def test_progress_reports_the_pixels_that_stopped():
    from photostereo import synthetic as sy
    from photostereo.estimate import estimate_normals

    stack = sy.render(sy.sphere((24, 24)), sy.grid_lights(6, 4), model="oren-nayar", roughness=0.4,
                      noise=0.01, seed=3).to_stack()
    calls = []
    estimate_normals(stack, "oren-nayar", roughness_mode="pixel", progress=lambda done, total: calls.append((done, total)))
    pixels = int(stack.mask.sum())
    assert len(calls) >= 2 and calls[-1] == (pixels, pixels)
    assert all(total == pixels for _, total in calls)
    assert all(a[0] <= b[0] for a, b in zip(calls, calls[1:]))


@pytest.mark.parametrize("model", MODELS)
def test_compiled_unit_shading_matches_the_reflectance_module(model):
    if on._kernels is None:
        pytest.skip("numba is not installed: the NumPy path is the only one")
    rng = np.random.default_rng(12)
    normals = np.vstack([sphere_normals(60, seed=12), np.zeros((1, 3))])  # a zero row (NaN normal) gives 0
    rough = rng.uniform(0.0, 0.9, 61)
    fast = on.unit_shading(model, normals, LIGHTS, rough)
    slow = radiance(model, normals, LIGHTS, 1.0, rough)
    np.testing.assert_allclose(fast, slow, rtol=1e-12, atol=1e-14)
    assert np.any(slow[:, :-1] == 0) and np.all(fast[:, -1] == 0)
    albedo = rng.uniform(0.05, 1.0, 61)  # per unit albedo at each pixel's own
    at_albedo = on.unit_shading(model, normals, LIGHTS, rough, albedo)
    np.testing.assert_allclose(at_albedo, radiance(model, normals, LIGHTS, albedo, rough) / albedo, rtol=1e-12,
                               atol=1e-14)


def test_a_pixel_with_zero_albedo_does_not_stall_the_shared_roughness():
    """A pixel whose observations are all 0 has albedo 0 and a zero Jacobian. Its damped solve
    had a subnormal floor (1e-312) and came out NaN, which the shared roughness's Schur sums
    spread to every pixel: the fit never accepted a step and kept its start (fujii+specular on
    DiLiGenT pot1's diffuse light: r 0.3, standard error NaN). Now that pixel takes a zero step."""
    solved = on._damped_solve(np.zeros((1, 3, 3)), np.zeros((1, 3)), np.ones(1))
    assert np.all(solved == 0.0)
    from photostereo.synthetic import render, ring_lights, sphere

    scene = render(sphere((24, 24)), ring_lights(12, polar_deg=45.0), model="oren-nayar", roughness=0.5, albedo=0.6)
    stack = scene.to_stack()
    intensities = stack.grey()[:, stack.mask].astype(np.float64)
    usable = np.ones(intensities.shape, dtype=bool)
    intensities[:, 0] = 0.0  # one black pixel, still counted as seen
    start = fit_lambertian(intensities, stack.light_directions, usable)
    result = fit_oren_nayar(intensities, stack.light_directions, usable, np.nan_to_num(start.normals),
                            np.nan_to_num(start.albedo), sample_pixels=None)
    assert result.info["roughness_converged"] and abs(result.info["roughness"] - 0.5) < 0.01
    assert np.all(np.isfinite(result.info["roughness_parameter_std_error"]))


@pytest.mark.parametrize("model", [m for m in MODELS if not LINEAR_IN_ALBEDO[m]])
def test_the_channel_albedo_of_the_models_not_linear_in_albedo_is_their_albedo(model):
    """The per-channel albedo was the least-squares scale of the shading at albedo 1, whose
    interreflection (multiple-scattering) term is that of a white surface: on a noise-free
    render at albedo 0.5, roughness 0.3 (exposure 1), eon read 0.483 and oren-nayar-full
    0.486, and a colour albedo (0.3, 0.5, 0.7) 2-5% low per channel. (The exposure fitted
    to the grey of a colour render is itself 7% low, 0.93: the grey of a non-linear model's
    channels is not that model at the grey albedo; the albedo in image units, which the
    fit's predictions use, does not depend on it.)"""
    from photostereo import synthetic as sy
    from photostereo.estimate import estimate_normals

    surface = sy.sphere((40, 40))
    lights = sy.cone_lights(12, half_angle_deg=40.0)
    grey = sy.render(surface, lights, model=model, roughness=0.3, albedo=0.5)
    estimate = estimate_normals(grey.to_stack(), model)
    inside = estimate.valid & grey.mask
    assert estimate.info["exposure"] == pytest.approx(1.0, rel=1e-3)
    assert np.median(estimate.albedo[inside]) / estimate.info["exposure"] == pytest.approx(0.5, rel=1e-3)
    truth = (0.3, 0.5, 0.7)
    colour = sy.render(surface, lights, model=model, roughness=0.3,
                       albedo=np.dstack([np.full((40, 40), value) for value in truth]))
    estimate = estimate_normals(colour.to_stack(), model)
    inside = estimate.valid & colour.mask
    assert np.median(estimate.albedo[inside], axis=0) == pytest.approx(truth, rel=5e-3)
