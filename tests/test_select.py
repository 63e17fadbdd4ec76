"""Automatic model selection: the criterion, the segmentation and the decisions on renders."""

import warnings

import numpy as np
import pytest
from scipy.optimize import approx_fprime
from scipy.stats import norm

from photostereo import synthetic as sy
from photostereo.errors import PhotostereoError
from photostereo.estimate import estimate_normals, fit_lambertian_robust, masked_observations
from photostereo.estimate.select import (
    choose,
    decision_grid,
    gain_spread,
    information_criterion,
    pixel_rss,
    roughness_levels,
    roughness_std,
    segment_roughness,
    select_model,
    upsample_labels,
)
from photostereo.evaluate import evaluate_normals
from photostereo.reflectance import radiance, retract

SIZE = 40
LIGHTS = sy.cone_lights(50, 45, seed=1)


def render(**kw):
    kw.setdefault("noise", 0.001)
    return sy.render(sy.sphere((SIZE, SIZE)), LIGHTS, **kw).to_stack()


def halves(left=0.2, right=0.6):
    """(H, W) roughness map: ``left`` on the left half of the image, ``right`` on the right."""
    cols = np.arange(SIZE)[None, :] * np.ones((SIZE, 1))
    return np.where(cols < SIZE // 2, left, right)


def select(stack, **kw):
    intensities, usable = masked_observations(stack)
    base = fit_lambertian_robust(intensities, stack.light_directions, usable)
    return select_model(intensities, stack.light_directions, usable, stack.mask, base, **kw)


def roughness_params(selection):
    pick = selection.info["decision"]
    name = "lambertian" if pick["granularity"] == "none" else pick["model"]
    return next(c["roughness_parameters"] for c in selection.info["candidates"]
                if c["model"] == name and c["granularity"] == pick["granularity"])


# ----------------------------------------------------------------- criterion


def test_criterion_matches_the_gaussian_likelihood_reference():
    """One noise scale for every pixel times the noise model's shape, at its maximum likelihood."""
    rng = np.random.default_rng(0)
    counts = rng.integers(4, 40, 30)
    variances = [rng.uniform(1e-6, 1e-4, n) for n in counts]  # v(I) of each observation
    residuals = [rng.normal(0, np.sqrt(3.0 * v)) for v in variances]
    chi2 = np.array([np.sum(r ** 2 / v) for r, v in zip(residuals, variances)])
    scale = chi2.sum() / counts.sum()
    loglik = sum(norm.logpdf(r, scale=np.sqrt(scale * v)).sum() for r, v in zip(residuals, variances))
    shape_term = sum(np.log(v).sum() for v in variances)  # the same for every candidate: left out
    params = 3 * counts.size + 1
    expected = -2 * loglik - shape_term + (params + 1) * np.log(counts.sum())
    assert information_criterion(chi2, counts, params) == pytest.approx(expected, rel=1e-10)


def test_criterion_penalises_parameters_and_floors_exact_fits():
    counts = np.full(10, 20)
    chi2 = np.full(10, 20.0)
    a = information_criterion(chi2, counts, 30)
    assert information_criterion(chi2, counts, 31) - a == pytest.approx(np.log(200))
    assert information_criterion(chi2 / 2, counts, 30) - a == pytest.approx(200 * np.log(0.5))
    assert np.isfinite(information_criterion(np.zeros(10), counts, 30))


def test_criterion_rejects_bad_input():
    with pytest.raises(PhotostereoError, match="counts"):
        information_criterion(np.ones(3), np.array([1, 0, 2]), 3)
    with pytest.raises(PhotostereoError, match="counts"):
        information_criterion(np.ones(3), np.ones(4, dtype=int), 3)


def test_choose_takes_the_simplest_within_the_margin():
    rows = [{"parameters": 0, "bic": 100.0}, {"parameters": 1, "bic": 95.0},
            {"parameters": 1, "bic": 80.0}, {"parameters": 50, "bic": 75.0}]
    assert choose(rows, margin=10.0) == 2  # 80 is within 10 of 75 and has fewer parameters
    assert choose(rows, margin=30.0) == 0
    assert choose(rows, margin=0.0) == 3
    tie = [{"parameters": 1, "bic": 10.0}, {"parameters": 1, "bic": 5.0}]
    assert choose(tie, margin=10.0) == 0  # equal cost: the earlier (reference) model
    with pytest.raises(PhotostereoError):
        choose([])


def test_pixel_rss_is_the_sum_over_used_observations():
    normals = np.array([[0.2, -0.1, 1.0], [0.0, 0.3, 1.0]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    obs = radiance("oren-nayar", normals, LIGHTS, 0.5, 0.4)
    used = np.ones(obs.shape, bool)
    used[:5, 0] = False
    obs[:5, 0] += 1.0  # unused: must not count
    obs[7, 1] += 0.01
    assert np.allclose(pixel_rss("oren-nayar", obs, used, LIGHTS, normals, 0.5, 0.4), [0.0, 1e-4])


# --------------------------------------------------- roughness uncertainty


def test_roughness_std_agrees_with_a_finite_difference_reference():
    rng = np.random.default_rng(1)
    normals = np.array([[0.3, 0.2, 1.0], [-0.5, 0.1, 1.0], [0.01, 0.0, 1.0]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    albedo, sigma = np.array([0.6, 0.8, 0.7]), 0.4
    used = rng.uniform(size=(len(LIGHTS), 3)) > 0.2
    s2 = np.array([1e-6, 4e-6, 1e-6])
    std = roughness_std("oren-nayar", used, LIGHTS, normals, albedo, sigma, s2)
    for p in range(3):
        def model(theta, p=p):
            n = retract(normals[p:p + 1], theta[None, :2])
            return radiance("oren-nayar", n, LIGHTS, theta[2], theta[3])[used[:, p], 0]

        theta = np.array([0.0, 0.0, albedo[p], sigma])
        jac = np.stack([approx_fprime(theta, lambda t, i=i: model(t)[i], 1e-7) for i in range(used[:, p].sum())])
        ref = np.sqrt(s2[p] * np.linalg.inv(jac.T @ jac)[3, 3])
        assert std[p] == pytest.approx(ref, rel=1e-3)
    # Facing the camera the roughness term vanishes: far less certain there.
    assert std[2] > 10 * max(std[0], std[1])


# -------------------------------------------------------------- segmentation


def test_roughness_levels_keep_only_distinct_levels():
    rng = np.random.default_rng(2)
    two = np.concatenate([rng.normal(0.2, 0.01, 300), rng.normal(0.6, 0.01, 200)])
    centres, labels = roughness_levels(two, min_step=0.05, min_count=20, max_levels=4)
    assert np.allclose(centres, [0.2, 0.6], atol=0.01)
    assert np.bincount(labels).tolist() == [300, 200]
    one = rng.normal(0.4, 0.01, 500)
    assert roughness_levels(one, min_step=0.05, min_count=20, max_levels=4)[0].size == 1


def test_segment_roughness_finds_a_step_and_ignores_unreliable_pixels():
    rng = np.random.default_rng(3)
    mask = np.ones((30, 30), bool)
    mask[:, :2] = False
    rough = np.where(np.arange(30)[None, :] < 17, 0.1, 0.5) + rng.normal(0, 0.01, (30, 30))
    std = np.full((30, 30), 0.01)
    std[10:20, 10:20] = np.inf  # unidentifiable: the values there say nothing
    rough[10:20, 10:20] = 0.3
    rough[0, 25] = 0.9  # a speck smaller than a region
    labels = segment_roughness(np.where(mask, rough, np.nan), std, mask, min_pixels=20)
    assert (labels[~mask] == -1).all()
    assert set(np.unique(labels[mask])) == {0, 1}
    left, right = labels[5, 5], labels[5, 28]
    assert left != right
    cols = np.arange(30)[None, :] * np.ones((30, 1), int)
    truth = np.where(cols < 17, left, right)
    assert np.mean(labels[mask] == truth[mask]) > 0.97


def test_segment_roughness_cardinality_and_bad_input():
    mask = np.zeros((5, 5), bool)
    assert (segment_roughness(np.zeros((5, 5)), np.zeros((5, 5)), mask, min_pixels=1) == -1).all()
    mask[1:4, 1:4] = True
    flat = segment_roughness(np.full((5, 5), 0.3), np.full((5, 5), np.inf), mask, min_pixels=2)
    assert (flat[mask] == 0).all()  # nothing reliable: one region
    with pytest.raises(PhotostereoError, match="min_pixels"):
        segment_roughness(np.zeros((5, 5)), np.zeros((5, 5)), mask, min_pixels=0)
    with pytest.raises(PhotostereoError, match="std"):
        segment_roughness(np.zeros((5, 5)), np.zeros((4, 5)), mask, min_pixels=1)


def test_decision_grid_and_upsampling():
    eligible = np.ones((50, 40), bool)
    stride = decision_grid(eligible, 500)
    assert eligible[::stride, ::stride].sum() <= 500 < eligible[::stride - 1, ::stride - 1].sum()
    assert decision_grid(eligible, 10**6) == 1
    grid = np.where(np.arange(0, 40, 3)[None, :] < 20, 0, 1) * np.ones((17, 1), int)
    full = upsample_labels(grid, 3, eligible)
    assert full.shape == (50, 40)
    assert (full[:, :19] == 0).all() and (full[:, 22:] == 1).all()


# ------------------------------------------------------------------ decisions


@pytest.mark.parametrize("noise", [0.001, 0.002])
def test_lambertian_renders_choose_lambertian_and_more_noise_adds_nothing(noise):
    stack = render(model="lambertian", noise=noise)
    selection = select(stack)
    assert selection.model == "lambertian-robust" and selection.roughness_mode is None
    assert roughness_params(selection) == 0
    assert selection.fit.roughness is None
    assert selection.info["noise_level"] == pytest.approx(noise, rel=0.25)


@pytest.mark.parametrize("sigma", [0.3, 0.6])
def test_rough_renders_choose_one_sigma(sigma):
    stack = render(model="oren-nayar", roughness=sigma)
    selection = select(stack, models=("oren-nayar",) if sigma > 0.5 else ("oren-nayar", "fujii", "eon"))
    assert (selection.model, selection.roughness_mode) == ("oren-nayar", "scene")
    assert selection.info["decision"]["roughness"] == pytest.approx(sigma, abs=0.02)
    assert np.nanmedian(selection.fit.roughness) == pytest.approx(sigma, abs=0.02)
    lambertian = next(c for c in selection.info["candidates"] if c["granularity"] == "none")
    assert lambertian["delta_bic"] > 1000


def test_other_reflectance_models_lose_to_the_one_that_rendered():
    stack = render(model="fujii", roughness=0.6)
    selection = select(stack, models=("oren-nayar", "fujii"), granularities=("scene",))
    assert selection.model == "fujii"
    assert selection.info["decision"]["roughness"] == pytest.approx(0.6, abs=0.03)
    compared = {c["model"]: c["delta_bic"] for c in selection.info["reflectance_models"]}
    assert compared["fujii"] == 0 and compared["oren-nayar"] > 10


def test_halves_of_different_roughness_choose_regions_with_the_boundary():
    stack = render(model="oren-nayar", roughness=halves(0.2, 0.6))
    selection = select(stack, models=("oren-nayar",))
    assert (selection.model, selection.roughness_mode) == ("oren-nayar", "region")
    labels = selection.regions
    mask = stack.mask
    assert (labels[~mask] == -1).all() and labels.max() == 1
    right = (np.arange(SIZE)[None, :] >= SIZE // 2) & mask
    right_label = np.bincount(labels[right]).argmax()
    truth = np.where(right, right_label, 1 - right_label)
    assert np.mean(labels[mask] == truth[mask]) >= 0.9
    sigmas = selection.info["decision"]["roughness"]
    assert sigmas[int(right_label)] == pytest.approx(0.6, abs=0.02)
    assert sigmas[int(1 - right_label)] == pytest.approx(0.2, abs=0.02)
    by = {c["granularity"]: c["delta_bic"] for c in selection.info["candidates"]}
    assert by["region"] == 0 and by["pixel"] > 10 and by["scene"] > 1000


def test_decision_on_a_grid_then_the_fit_on_every_pixel():
    stack = render(model="oren-nayar", roughness=0.4)
    selection = select(stack, models=("oren-nayar",), decision_pixels=200)
    assert selection.info["stride"] >= 2 and selection.info["decision_pixels"] <= 200
    assert selection.fit.valid.sum() > 0.95 * stack.mask.sum()
    assert np.nanmedian(selection.fit.roughness) == pytest.approx(0.4, abs=0.02)


def test_select_model_rejects_bad_options():
    stack = render(model="lambertian")
    with pytest.raises(PhotostereoError, match="models"):
        select(stack, models=("lambertian",))
    with pytest.raises(PhotostereoError, match="granularities"):
        select(stack, granularities=("tile",))
    with pytest.raises(PhotostereoError, match="decision_pixels"):
        select(stack, decision_pixels=3)
    intensities, usable = masked_observations(stack)
    base = fit_lambertian_robust(intensities, stack.light_directions, usable)
    with pytest.raises(PhotostereoError, match="mask"):
        select_model(intensities, stack.light_directions, usable, np.zeros_like(stack.mask), base)


def test_estimate_normals_auto_reports_the_decision():
    stack = render(model="oren-nayar", roughness=0.4)
    est = estimate_normals(stack, "auto")
    assert est.info["model"] == "oren-nayar"
    selection = est.info["selection"]
    assert selection["decision"]["granularity"] == "scene"
    assert selection["summary"].startswith("model selection: oren-nayar, one roughness for the scene")
    assert {c["granularity"] for c in selection["candidates"]} >= {"none", "scene", "pixel"}
    assert evaluate_normals(est.normals, stack.normals_gt, stack.mask)["mean"] < 0.2
    assert np.isfinite(est.albedo[est.valid]).all()


def test_decide_only_leaves_the_fit_to_the_caller():
    stack = render(model="oren-nayar", roughness=0.4)
    selection = select(stack, models=("oren-nayar",), granularities=("scene",), final_fit=False)
    assert selection.fit is None
    assert (selection.model, selection.roughness_mode) == ("oren-nayar", "scene")
    assert [c["granularity"] for c in selection.info["candidates"]] == ["none", "scene"]


@pytest.mark.parametrize("lights", [4, 5, 6])
def test_few_lights_decide_and_do_as_well_as_the_rough_model(lights):
    """The shared noise model lets pixels with 4-7 lights take part: auto decides."""
    stack = sy.render(sy.sphere((48, 48)), sy.cone_lights(lights, 45, seed=11), model="oren-nayar", roughness=0.4,
                      albedo=0.7, noise=0.002).to_stack()
    auto = estimate_normals(stack, "auto")
    rough = estimate_normals(stack, "oren-nayar")
    assert auto.info["model"] == "oren-nayar"
    assert auto.info["selection"]["decision"]["granularity"] == "scene"
    error = evaluate_normals(auto.normals, stack.normals_gt, stack.mask)["mean"]
    assert error <= evaluate_normals(rough.normals, stack.normals_gt, stack.mask)["mean"] + 1e-6
    if lights == 6:
        assert error <= 0.5


def test_too_few_observations_per_pixel_keep_lambertian():
    stack = sy.render(sy.sphere((16, 16)), sy.cone_lights(3, 30, seed=2), model="oren-nayar", roughness=0.5,
                      noise=0.001).to_stack()
    selection = select(stack)
    assert selection.model == "lambertian-robust" and selection.info["candidates"] == []
    assert "too few" in selection.info["summary"]


def test_gain_spread_tells_a_shared_gain_from_a_few_pixels():
    simple = np.full(100, 40.0)
    shared = gain_spread(simple, np.full(100, 20.0))
    assert shared["pixels_improved"] == 1.0 and shared["gain_share_top10"] == pytest.approx(0.1)
    few = simple.copy()
    few[:5] = 1.0
    local = gain_spread(simple, few)
    assert local["pixels_improved"] == 0.05 and local["gain_share_top10"] == pytest.approx(1.0)
    assert gain_spread(simple, simple)["gain_share_top10"] is None


def test_a_roughness_with_no_pixel_to_judge_it_by_warns_of_nothing():
    """Under 3 lights no pixel has the 4 usable observations that judging a scene roughness
    takes; the evidence's spread of an empty gain was NumPy's mean of an empty slice, which
    the CLI printed as 'photostereo: warning: Mean of empty slice'."""
    empty = gain_spread(np.zeros(0), np.zeros(0))
    assert empty == {"pixels_improved": None, "gain_share_top10": None}
    stack = sy.render(sy.sphere((SIZE, SIZE)), sy.ring_lights(3, polar_deg=45.0), noise=0.001).to_stack()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        evidence = estimate_normals(stack, "oren-nayar").info["roughness_evidence"]
    assert not evidence["judged"] and evidence["pixels"] == 0 and evidence["pixels_improved"] is None


def test_a_roughness_indistinguishable_from_zero_is_lambertian():
    stack = sy.render(sy.sphere((SIZE, SIZE)), sy.cone_lights(24, 45, seed=1), noise=0.02).to_stack()
    selection = select(stack, models=("oren-nayar",), granularities=("scene",))
    scene = next(c for c in selection.info["candidates"] if c["granularity"] == "scene")
    assert scene["delta_bic"] == 0 and scene["roughness_zero"]  # it won the criterion ...
    assert selection.model == "lambertian-robust" and selection.roughness_mode is None  # ... with no roughness


def test_when_lambertian_wins_the_fit_returned_is_the_one_scored():
    from photostereo.noise import NoiseModel

    stack = render(model="lambertian", noise=0.02)
    intensities, usable = masked_observations(stack)
    lights = stack.light_directions
    base = fit_lambertian_robust(intensities, lights, usable)
    selection = select_model(intensities, lights, usable, stack.mask, base)
    assert selection.model == "lambertian-robust" and selection.fit is base
    record = selection.info["noise"]
    noise = NoiseModel(record["offset"], record["gain"])
    grid = base.valid & (usable.sum(axis=0) >= 4)
    assert selection.info["decision_pixels"] == grid.sum()  # stride 1: the grid is every eligible pixel
    weights = np.where(usable[:, grid], 1.0 / noise.variance(intensities[:, grid]), 0.0)
    chi2 = pixel_rss("lambertian", intensities[:, grid], usable[:, grid], lights, base.normals[grid],
                     base.albedo[grid], 0.0, weights)
    lambertian = selection.info["candidates"][0]
    assert lambertian["granularity"] == "none" and lambertian["chi2"] == pytest.approx(chi2.sum(), rel=1e-9)


def test_the_per_pixel_and_region_candidates_are_fitted_only_where_they_can_count():
    """A glossy Lambertian sphere: the per-pixel roughness explains nothing of the misfit on
    the probe, so neither it nor the regions are fitted on the grid."""
    stack = sy.render(sy.sphere((SIZE, SIZE)), LIGHTS, specular=0.3, shininess=20, noise=0.002).to_stack()
    selection = select(stack, models=("oren-nayar",))
    assert selection.model == "lambertian-robust"
    assert [c["granularity"] for c in selection.info["candidates"]] == ["none", "scene"]
    assert "oren-nayar pixel and region" in selection.info["skipped"][0]
    rough = select(render(model="oren-nayar", roughness=halves(0.2, 0.6)), models=("oren-nayar",))
    assert "skipped" not in rough.info


def test_auto_reports_the_progress_of_its_final_rough_fit():
    from photostereo import synthetic as sy
    from photostereo.estimate import estimate_normals

    stack = sy.render(sy.sphere((64, 64)), sy.grid_lights(8, 5), model="oren-nayar", roughness=0.5,
                      noise=0.002, seed=4).to_stack()
    calls = []
    est = estimate_normals(stack, "auto", progress=lambda done, total: calls.append((done, total)))
    assert est.info["model"] == "oren-nayar"
    pixels = int(stack.mask.sum())
    assert calls and calls[-1] == (pixels, pixels)
    assert all(a[0] <= b[0] for a, b in zip(calls, calls[1:]))


# ------------------------------------------------------- held-out lights


def test_auto_trims_a_glossy_object_where_trimming_predicts_held_out_lights_better():
    """Trimming helps the glossy sphere (its highlights bias every-observation Lambertian) and
    hurts the matte, noisier one (fewer observations); auto tells which from held-out lights,
    and where trimming pays fits the highlights with lobes."""
    glossy = render(specular=0.5, shininess=50, noise=0.002)
    matte = render(noise=0.01)
    for stack, trims in ((glossy, True), (matte, False)):
        auto = estimate_normals(stack, "auto")
        errors = {name: evaluate_normals(est.normals, stack.normals_gt, stack.mask)["mean"] for name, est in (
            ("auto", auto), ("robust", estimate_normals(stack, "lambertian-robust")),
            ("trimmed", estimate_normals(stack, "lambertian-robust", trim=(0.1, 0.5))))}
        verdict = auto.info["selection"]["trimming"]
        assert verdict["richer_predicts_better"] is trims
        assert auto.info["model"] == ("lambertian+specular" if trims else "lambertian-robust")
        if trims:  # both beat every-observation robust Lambertian, the lobes the more
            assert errors["auto"] < 0.6 * errors["trimmed"] and errors["trimmed"] < 0.6 * errors["robust"]
        else:
            assert errors["auto"] == pytest.approx(errors["robust"], abs=1e-9)
            assert errors["robust"] < errors["trimmed"]
    assert estimate_normals(glossy, "auto", trim=(0.1, 0.5)).info["selection"]["trimming"] is None


def test_held_out_error_predicts_each_fold_from_the_other_lights():
    from photostereo.estimate.select import held_out_error

    stack = render(model="lambertian", noise=0.0)
    intensities, usable = masked_observations(stack)
    lights = stack.light_directions
    seen = []

    def predict(train):
        seen.append(np.flatnonzero(~train.any(axis=1)))
        fit = fit_lambertian_robust(intensities, lights, train)
        return np.maximum(lights @ (fit.normals * fit.albedo[:, None]).T, 0.0)

    error = held_out_error(intensities, lights, usable, usable, predict, folds=4)
    assert [list(rows) for rows in seen] == [list(range(k, lights.shape[0], 4)) for k in range(4)]
    assert np.isnan(error[~usable]).all() and np.nanmax(error) < 1e-4  # an exact render predicts itself


def test_select_model_reports_each_decision_step():
    stack = render(model="oren-nayar", roughness=halves(0.2, 0.6))
    calls = []
    selection = select(stack, decision_progress=lambda done, total: calls.append((done, total)))
    assert selection.roughness_mode == "region"
    total = calls[-1][1]
    assert calls[-1] == (total, total) and len(calls) >= 5  # Lambertian, scene, probe, pixel, region, ...
    assert [done for done, _ in calls] == sorted(done for done, _ in calls)
    assert {t for _, t in calls} == {total}


def test_errors_in_the_light_directions_do_not_hide_the_roughness():
    """Light directions each 4 degrees off: most of Lambertian's misfit is the calibration, which
    no reflectance explains, yet Oren-Nayar's normals are several times better; auto keeps it."""
    stack = sy.render(sy.sphere((SIZE, SIZE)), LIGHTS, model="oren-nayar", roughness=0.4, noise=0.002).to_stack()
    rng = np.random.default_rng(7)
    lights = stack.light_directions
    tangent = rng.standard_normal(lights.shape)
    tangent -= np.sum(tangent * lights, axis=1, keepdims=True) * lights
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    off = stack.with_lights(np.cos(np.radians(4.0)) * lights + np.sin(np.radians(4.0)) * tangent)
    auto = estimate_normals(off, "auto")
    errors = {name: evaluate_normals(est.normals, off.normals_gt, off.mask)["mean"]
              for name, est in (("auto", auto), ("rough", estimate_normals(off, "oren-nayar")),
                                ("lambertian", estimate_normals(off, "lambertian-robust")))}
    assert errors["rough"] < errors["lambertian"] / 2
    assert auto.info["model"] == "oren-nayar" and errors["auto"] <= errors["rough"] + 0.05
    assert auto.info["selection"]["held_out"]["richer_predicts_better"]


def test_regions_decided_on_a_coarse_grid_have_their_boundary_at_pixel_resolution():
    """The decision grid takes every 4th pixel, the true boundary is not on it: each pixel near
    the boundary joins the region whose roughness fits it, so none is on the wrong side."""
    size, boundary = 48, 21
    columns = np.arange(size)[None, :] * np.ones((size, 1))
    stack = sy.render(sy.sphere((size, size)), LIGHTS, model="oren-nayar", noise=0.001,
                      roughness=np.where(columns < boundary, 0.2, 0.6)).to_stack()
    selection = select(stack, models=("oren-nayar",), decision_pixels=150)
    assert selection.roughness_mode == "region" and selection.info["stride"] >= 3
    labels, mask = selection.regions, stack.mask
    right = (columns >= boundary) & mask
    right_label = np.bincount(labels[right]).argmax()
    truth = np.where(right, right_label, 1 - right_label)
    assert labels.max() == 1 and np.sum((labels != truth) & mask) <= 2


def test_auto_fits_robust_lambertian_to_every_pixel_once(monkeypatch):
    """One robust Lambertian fit of every pixel is made: the noise model's, of the loader's
    flags. The refinement's, of what the noise calls lit (one here), fits only the pixels whose
    set changed, and so does auto's start, of the per-pixel dark rule's set (the noise model
    cannot come from that one: :func:`test_auto_holds_like_oren_nayar_where_most_lit_observations_are_shadowed`),
    from the refinement's last fit."""
    import photostereo.estimate.lambertian as lambertian

    stack = render(model="lambertian", noise=0.01)
    pixels = int(stack.mask.sum())
    sizes = []
    every_fit = lambertian._counted_robust_fit  # fit_lambertian_robust and the refits go through it

    def counted(intensities, lights, valid=None, *args, **kwargs):
        if valid is not None and valid.any(axis=1).all():  # not a held-out-light fit
            sizes.append(intensities.shape[1])
        return every_fit(intensities, lights, valid, *args, **kwargs)

    monkeypatch.setattr(lambertian, "_counted_robust_fit", counted)
    est = estimate_normals(stack, "auto")
    assert est.info["model"] == "lambertian-robust" and not est.info["selection"]["trimming"]["richer_predicts_better"]
    assert sizes.count(pixels) == 1 and sizes[0] == pixels
    assert len(sizes) == 3 and 0 < min(sizes) and max(sizes[1:]) < pixels


def test_auto_never_trims_noise_level_shadows_into_the_fit():
    """1% noise and 29% of the lit observations in cast shadow at noise level: the shadows
    are the middle of each pixel's ranking, so trimming within the unshadowed set kept
    them (66.7 deg against robust Lambertian's 14.4); auto trims within the noise model's lit set."""
    from benchmarks.scenes import build_scene
    from benchmarks.stability import BASE
    from photostereo.estimate import estimate_normals
    from photostereo.evaluate import evaluate_normals

    stack = build_scene(BASE.with_(noise=0.01, occluded=0.4)).stack
    errors = {model: evaluate_normals(estimate_normals(stack, model).normals, stack.normals_gt, stack.mask)["mean"]
              for model in ("auto", "lambertian-robust")}
    assert errors["auto"] <= errors["lambertian-robust"] + 0.5


@pytest.mark.parametrize("noise, occluded", [(0.002, 0.6), (0.01, 0.4)])
def test_auto_holds_like_oren_nayar_where_most_lit_observations_are_shadowed(noise, occluded):
    """The stability sweeps' hard points (lit observations blacked out to the noise level):
    the noise model came from the per-pixel dark rule's set, which keeps such observations,
    and grew with the misfit until no pixel had 4 lit observations (sd 0.18 for a true 0.002)
    or roughness was declined: auto gave robust Lambertian's 20.3 and 14.4 deg where
    Oren-Nayar gets 0.34 and 1.75."""
    from benchmarks.scenes import build_scene
    from benchmarks.stability import BASE
    from photostereo.estimate import estimate_normals
    from photostereo.evaluate import evaluate_normals

    stack = build_scene(BASE.with_(noise=noise, occluded=occluded)).stack
    estimates = {model: estimate_normals(stack, model) for model in ("auto", "oren-nayar")}
    errors = {model: evaluate_normals(est.normals, stack.normals_gt, stack.mask)["mean"]
              for model, est in estimates.items()}
    assert estimates["auto"].info["model"] == "oren-nayar"
    assert errors["auto"] <= errors["oren-nayar"] + 0.05


# ------------------------------------------------------------ scene roughness evidence


def test_scene_roughness_evidence_keeps_a_rendered_roughness_and_declines_a_forced_one():
    """Rendered sigma 0.4: kept, explaining about all of Lambertian's misfit. A Lambertian
    render fitted at a forced sigma 0.3: the fit is worse than Lambertian on most pixels,
    so it is no evidence (there is no gain to share)."""
    from photostereo.estimate.oren_nayar import fit_oren_nayar
    from photostereo.estimate.select import scene_roughness_evidence
    from photostereo.noise import NoiseModel

    noise = NoiseModel(offset=0.001 ** 2, gain=0.0)
    verdicts = {}
    for name, rendered, forced in (("rough", 0.4, {}), ("lambertian", 0.0, {"roughness_init": 0.3,
                                                                           "roughness_fixed": True})):
        stack = render(model="oren-nayar", roughness=rendered)
        y, usable = masked_observations(stack)
        start = fit_lambertian_robust(y, stack.light_directions, usable)
        rough = fit_oren_nayar(y, stack.light_directions, usable, start.normals, start.albedo, **forced)
        verdicts[name] = scene_roughness_evidence(y, usable, stack.light_directions, start, rough, "oren-nayar",
                                                  noise)
    assert verdicts["rough"]["admitted"] and verdicts["rough"]["explained"] > 0.9
    assert abs(verdicts["rough"]["fitted_roughness"] - 0.4) < 0.01
    assert not verdicts["lambertian"]["admitted"] and verdicts["lambertian"]["gain_share_top10"] is None
    assert "not evidence of roughness" in verdicts["lambertian"]["summary"]
    assert verdicts["rough"]["pixels"] == int(stack.mask.sum())  # under EVIDENCE_PIXELS: every pixel


def test_rough_models_keep_their_rendered_roughness_with_the_evidence_rule():
    """The rule changes nothing where the roughness is real: each rough model on its own render."""
    for model, roughness in (("oren-nayar", 0.5), ("fujii", 0.7), ("eon", 0.6), ("oren-nayar-full", 0.4)):
        stack = render(model=model, roughness=roughness, noise=0.01)
        est = estimate_normals(stack, model)
        assert est.info["roughness_evidence"]["admitted"], (model, est.info["roughness_evidence"])
        assert abs(est.info["roughness"] - roughness) < 0.05, model


def test_roughness_evidence_rejects_a_non_boolean():
    with pytest.raises(PhotostereoError, match="roughness_evidence"):
        estimate_normals(render(), "oren-nayar", roughness_evidence="yes")


@pytest.mark.realdata
def test_oren_nayar_declines_a_roughness_that_lowers_the_residual_but_worsens_the_normals():
    """UW's matte grey sphere with its lights.txt: a scene sigma of 0.16 lowers the misfit and
    takes the normals from 4.65 to 5.77 deg (against the sphere fitted to the mask). It explains
    12% of Lambertian's misfit beyond the noise: not evidence, so Oren-Nayar is fitted at 0
    and no worse than robust Lambertian (#16)."""
    from tests.conftest import data_root
    from photostereo.calibration import sphere_from_mask, sphere_normals
    from photostereo.io import load_stack

    uw = data_root() / "UW_psmImages" / "psmImages"
    if not (uw / "gray.txt").exists():
        pytest.skip(f"UW psmImages not found under {uw}")
    gray = load_stack(uw / "gray.txt")
    truth = sphere_normals(sphere_from_mask(gray.mask), gray.shape, 0.8)
    inner = np.isfinite(truth[..., 0]) & gray.mask

    def error(est):
        cos = np.clip(np.sum(np.nan_to_num(est.normals[inner]) * truth[inner], axis=1), -1, 1)
        return float(np.degrees(np.arccos(cos)).mean())

    judged = estimate_normals(gray, "oren-nayar")
    kept = estimate_normals(gray, "oren-nayar", roughness_evidence=False)
    lambertian = estimate_normals(gray, "lambertian-robust")
    evidence = judged.info["roughness_evidence"]
    assert not evidence["admitted"] and judged.info["roughness"] == 0.0
    assert evidence["fitted_roughness"] == pytest.approx(kept.info["roughness"]) and kept.info["roughness"] > 0.1
    assert np.nanmean(kept.residual[gray.mask]) < np.nanmean(judged.residual[gray.mask])  # the richer fits better
    assert error(kept) > error(judged) + 0.5  # ... and its normals are worse
    assert error(judged) <= error(lambertian) + 0.01
    # the reference model's evidence does not rescue another model's roughness here
    fujii = estimate_normals(gray, "fujii").info
    assert fujii["roughness"] == 0.0 and not fujii["roughness_evidence"]["reference"]["admitted"]


def test_other_rough_models_keep_a_roughness_that_the_qualitative_model_shows():
    """The stability sweep's sphere within 20 deg of the view, rendered with qualitative
    Oren-Nayar sigma 0.4: Fujii's own roughness explains little of the misfit (its shape is
    not the shading's), yet it helps the normals; qualitative Oren-Nayar on the same light is
    evidence of roughness, so Fujii keeps its fit."""
    from benchmarks.scenes import build_scene
    from benchmarks.stability import BASE

    stack = build_scene(BASE.with_(cap_deg=20.0)).stack
    truth = stack.normals_gt[stack.mask]

    def error(est):
        return float(np.degrees(np.arccos(np.clip(np.sum(est.normals[stack.mask] * truth, axis=1), -1, 1))).mean())

    fujii = estimate_normals(stack, "fujii")
    evidence = fujii.info["roughness_evidence"]
    assert evidence["explained"] < 0.2  # its own evidence: declined
    assert evidence["admitted"] and evidence["reference"]["admitted"]
    assert abs(evidence["reference"]["fitted_roughness"] - 0.4) < 0.02
    assert fujii.info["roughness"] == evidence["fitted_roughness"] > 0.0
    assert "kept, as oren-nayar's scene roughness" in evidence["summary"]
    assert error(fujii) < error(estimate_normals(stack, "lambertian-robust")) - 0.4


@pytest.mark.parametrize("lights, judged", [(4, True), (3, False)])
def test_few_lights_keep_a_rendered_roughness(lights, judged):
    """The stability sweep's few lights (sigma 0.4): with 4, the gain is judged on the pixels
    with 4 usable observations, as auto's are (with the 3-observation pixels, which either
    model fits exactly, the share read 0.91 and sigma was declined: 9.97 deg against 2.42);
    with 3 no pixel has 4, so nothing is judged and the fitted value stays."""
    from benchmarks.scenes import build_scene
    from benchmarks.stability import BASE

    stack = build_scene(BASE.with_(lights=lights)).stack
    evidence = estimate_normals(stack, "oren-nayar").info["roughness_evidence"]
    assert evidence["admitted"] and evidence["judged"] == judged, evidence
    if judged:
        assert evidence["gain_share_top10"] < 0.9 and evidence["explained"] > 0.9


def test_the_evidence_says_when_lambertian_fits_within_the_noise():
    """Where Lambertian's misfit is within the noise there is none beyond it to explain, and that
    test is not applied; the reason read 'none of Lambertian's misfit beyond the noise explained;
    kept', as though the roughness had explained 0% of it and been kept all the same."""
    from photostereo.estimate import fit_lambertian_robust, masked_observations
    from photostereo.estimate.oren_nayar import fit_oren_nayar
    from photostereo.estimate.select import scene_roughness_evidence
    from photostereo.noise import NoiseModel

    stack = sy.render(sy.sphere((32, 32)), sy.ring_lights(12, polar_deg=45.0), model="oren-nayar",
                      roughness=0.3).to_stack()
    y, usable = masked_observations(stack)
    start = fit_lambertian_robust(y, stack.light_directions, usable)
    rough = fit_oren_nayar(y, stack.light_directions, usable, start.normals, start.albedo)
    evidence = scene_roughness_evidence(y, usable, stack.light_directions, start, rough, "oren-nayar",
                                        NoiseModel(offset=0.05 ** 2, gain=0.0))  # noise far above the misfit
    assert evidence["explained"] is None and evidence["admitted"]
    assert "Lambertian fits within the noise (no misfit beyond it to explain)" in evidence["reason"]
    assert "none of Lambertian's misfit" not in evidence["summary"]
