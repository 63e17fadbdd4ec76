"""Robust losses by iteratively reweighted least squares: the weighted normal equations,
agreement with a slow per-pixel reference, and what a robust loss buys on outliers."""

import dataclasses

import numpy as np
import pytest

import photostereo.synthetic as sy
from photostereo.errors import PhotostereoError
from photostereo.estimate import estimate_normals
from photostereo.estimate import oren_nayar as on
from photostereo.estimate.lambertian import fit_lambertian_robust
from photostereo.estimate.observations import LOSS_TUNING, fit_robust, robust_weights
from photostereo.evaluate import evaluate_normals
from photostereo.noise import NoiseModel
from photostereo.reflectance import LINEAR_IN_ALBEDO, MODELS, radiance, retract

LIGHTS = sy.cone_lights(24, 40, seed=4)


def weighted_cost(model, obs, weights, normals, albedo, rough, project):
    """sum_k w (f - y)^2 per pixel, the albedo projected (non-negative) when ``project``."""
    value = radiance(model, normals, LIGHTS, 1.0 if project else albedo, rough).T  # (P, K)
    if project:
        albedo = np.maximum((weights * value * obs).sum(axis=1) / (weights * value * value).sum(axis=1), 0.0)
    return (weights * (albedo[:, None] * value - obs) ** 2).sum(axis=1) if project else \
        (weights * (value - obs) ** 2).sum(axis=1)


@pytest.mark.parametrize("model", [m for m in MODELS if m != "lambertian"])
def test_weighted_normal_equations_are_the_gradient_of_the_weighted_cost(model):
    """Central differences of sum_k w r^2 against 2 J^T W r, the normal's steps and the roughness;
    unit weights give the unweighted equations to rounding (not bit for bit: the kernel is
    compiled with fastmath, whose vectorised sums may group terms by the arrays' alignment,
    and a whole-suite run once differed in the last bits for oren-nayar-full and eon)."""
    rng = np.random.default_rng(3)
    normals = np.array([[0.2, -0.1, 0.97], [-0.3, 0.25, 0.92], [0.05, 0.4, 0.91]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    albedo, rough = np.full(3, 0.6), np.full(3, 0.4)
    obs = (radiance(model, normals, LIGHTS, albedo, rough) * rng.uniform(0.7, 1.3, (24, 3))).T
    weights = rng.uniform(0.0, 1.0, obs.shape)
    used = np.ones(obs.shape, dtype=bool)
    for project in [True, False] if LINEAR_IN_ALBEDO[model] else [False]:
        eq = on._equations(model, obs, np.sqrt(weights), LIGHTS, normals, albedo, rough, True, project)
        assert np.allclose(eq.cost, weighted_cost(model, obs, weights, normals, albedo, rough, project), rtol=1e-10)
        h = 1e-6
        for j in range(2):
            step = np.zeros((3, 2))
            step[:, j] = h
            up = weighted_cost(model, obs, weights, retract(normals, step), albedo, rough, project)
            down = weighted_cost(model, obs, weights, retract(normals, -step), albedo, rough, project)
            np.testing.assert_allclose((up - down) / (2 * h), 2 * eq.gradient[:, j], rtol=1e-5)
        up = weighted_cost(model, obs, weights, normals, albedo, rough + h, project)
        down = weighted_cost(model, obs, weights, normals, albedo, rough - h, project)
        np.testing.assert_allclose((up - down) / (2 * h), 2 * eq.gradient[:, -1], rtol=1e-5)
        plain = on._equations(model, obs, used, LIGHTS, normals, albedo, rough, True, project)
        ones = on._equations(model, obs, np.ones(obs.shape), LIGHTS, normals, albedo, rough, True, project)
        np.testing.assert_allclose(plain.hessian, ones.hessian, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(plain.cost, ones.cost, rtol=1e-12, atol=1e-15)
        twin = on._equations_numpy(model, obs, np.sqrt(weights), LIGHTS, normals, albedo, rough, True, project)
        np.testing.assert_allclose(eq.hessian, twin.hessian, rtol=1e-9, atol=1e-12)


def reference_irls(y, usable, normals, albedo, noise, loss, rounds):
    """Robust Lambertian IRLS pixel by pixel: weighted linear least squares in plain NumPy."""
    normals, albedo = normals.copy(), albedo.copy()
    for pixel in range(y.shape[1]):
        keep = usable[:, pixel]
        lights, obs = LIGHTS[keep], y[keep, pixel].astype(np.float64)
        g = albedo[pixel] * normals[pixel]
        for _ in range(rounds):
            predicted = np.maximum(lights @ g, 0.0)
            w = robust_weights((obs - predicted) / noise.std(predicted), loss)
            if np.count_nonzero(w) < 3:  # too few left: every observation at weight 1
                w = np.ones_like(w)
            root = np.sqrt(w)
            g = np.linalg.lstsq(lights * root[:, None], obs * root, rcond=None)[0]
        albedo[pixel] = np.linalg.norm(g)
        normals[pixel] = g / albedo[pixel]
    return normals


@pytest.mark.parametrize("loss", ["cauchy", "tukey"])
def test_robust_lambertian_agrees_with_a_slow_reference_irls(loss, monkeypatch):
    """Pixels that every light reaches (no attached shadow), 10% of observations spoiled by +0.3."""
    import photostereo.estimate.observations as ob

    monkeypatch.setattr(ob, "WEIGHT_TOLERANCE", 0.0)  # the reference runs every round
    rng = np.random.default_rng(8)
    normals = np.column_stack([rng.uniform(-0.2, 0.2, (40, 2)), np.ones(40)])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    y = radiance("lambertian", normals, LIGHTS, 0.5, 0.0) + rng.normal(0, 0.004, (24, 40))
    y += np.where(rng.random(y.shape) < 0.1, 0.3, 0.0)
    usable = np.ones(y.shape, dtype=bool)
    start = fit_lambertian_robust(y, LIGHTS, usable)
    noise = NoiseModel(0.004 ** 2, 0.0)
    fit, weights = fit_robust(y, LIGHTS, usable, start, "lambertian-robust", noise, loss)
    reference = reference_irls(y, usable, start.normals, start.albedo, noise, loss, fit.info["loss"]["rounds"])
    error = np.degrees(np.arccos(np.clip(np.sum(fit.normals * reference, axis=1), -1, 1)))
    # the LM stops at 1% of each pixel's noise-limited sd; the reference solves exactly
    assert error.max() < 0.05 and np.median(error) < 1e-3
    plain = np.degrees(np.arccos(np.clip(np.sum(start.normals * reference, axis=1), -1, 1)))
    assert np.median(plain) > 0.5  # what the loss moved
    assert fit.info["loss"]["c"] == LOSS_TUNING[loss] and weights.min() < 0.2


@pytest.fixture(scope="module")
def spoiled_sphere():
    """A sigma = 0.4 Oren-Nayar sphere, 24 lights, 0.5% noise, 10% of observations +0.3 of full
    scale (highlights and interreflections the model has no term for)."""
    scene = sy.render(sy.sphere((32, 32)), sy.cone_lights(24, 45, seed=1), model="oren-nayar", roughness=0.4,
                      albedo=0.5, noise=0.005, seed=2)
    raw = scene.raw_images.astype(np.float64)
    hit = np.random.default_rng(5).random(raw.shape[:3]) < 0.1
    raw[hit] = np.minimum(raw[hit] + 0.3 * 65535, 65535)
    return dataclasses.replace(scene, raw_images=raw.astype(np.uint16)).to_stack()


def test_a_robust_loss_holds_where_least_squares_is_pulled_off(spoiled_sphere):
    """Least squares: 17.0 deg mean; Tukey 3.3 deg (median 0.70) and sigma 0.38."""
    stack = spoiled_sphere
    errors = {}
    for loss in ("l2", "tukey"):
        est = estimate_normals(stack, "oren-nayar", loss=loss)
        errors[loss] = evaluate_normals(est.normals, stack.normals_gt, stack.mask)
    assert errors["l2"]["median"] > 10.0
    assert errors["tukey"]["median"] < 1.0 and errors["tukey"]["mean"] < 0.3 * errors["l2"]["mean"]
    assert est.info["roughness"] == pytest.approx(0.4, abs=0.03)
    assert est.info["loss"]["loss"] == "tukey"


def test_the_loss_is_refused_where_nothing_is_fitted(spoiled_sphere):
    with pytest.raises(PhotostereoError, match="^loss: 'cauchy' is for the fitted models, not 'lambertian'"):
        estimate_normals(spoiled_sphere, "lambertian", loss="cauchy")
    with pytest.raises(PhotostereoError, match="^loss"):
        estimate_normals(spoiled_sphere, "oren-nayar", loss="huber")


def test_reconstruct_loss_option(spoiled_sphere, tmp_path, capsys):
    """``--loss tukey`` reaches the fit and the report; misuse is one line, exit 2, nothing written."""
    import json

    from photostereo.cli.main import main

    scene = sy.render(sy.sphere((24, 24)), sy.cone_lights(16, 45, seed=1), albedo=0.5, noise=0.005, seed=2)
    raw = scene.raw_images.astype(np.float64)
    hit = np.random.default_rng(5).random(raw.shape[:3]) < 0.1
    raw[hit] = np.minimum(raw[hit] + 0.3 * 65535, 65535)
    folder = sy.write_scene(dataclasses.replace(scene, raw_images=raw.astype(np.uint16)), tmp_path / "stack")
    errors = {}
    for loss in ("l2", "tukey"):
        assert main(["reconstruct", str(folder), "-o", str(tmp_path / loss), "--model", "lambertian-robust",
                     "--loss", loss, "--quiet"]) == 0
        report = json.loads((tmp_path / loss / "report.json").read_text())
        errors[loss] = report["errors_deg"]["median"]
    assert report["estimation"]["loss"]["loss"] == "tukey" and report["parameters"]["loss"] == "tukey"
    assert errors["tukey"] < 0.5 * errors["l2"]
    capsys.readouterr()
    for bad, words in ((["--loss", "cauchy"], "--loss: 'cauchy' is for the fitted models, not --model auto"),
                       (["--loss", "tukey", "--model", "oren-nayar", "--tile-rows", "8"], "--loss: not available"),
                       # refused before the images are read, naming the option (was "loss: ...", from the fit)
                       (["--loss", "cauchy", "--model", "lambertian+specular"],
                        "error: --loss: --model lambertian+specular fits with its own Cauchy loss")):
        assert main(["reconstruct", str(folder), "-o", str(tmp_path / "bad"), *bad]) == 2
        err = capsys.readouterr().err
        assert words in err and len(err.strip().splitlines()) == 1
        assert not (tmp_path / "bad").exists()


def test_robust_fits_name_what_is_missing():
    with pytest.raises(PhotostereoError, match="^loss: 'huber' is not one of l2, cauchy, tukey"):
        robust_weights(np.zeros((2, 2)), "huber")
    with pytest.raises(PhotostereoError, match="^noise: the 'cauchy' loss scales the residuals"):
        fit_robust(np.zeros((3, 2)), np.eye(3), np.ones((3, 2), bool), None, "oren-nayar", None, "cauchy")
