"""Lambertian least squares: exactness, robustness, and the official DiLiGenT baseline."""

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from photostereo import synthetic as sy
from photostereo.errors import PhotostereoError
from photostereo.estimate import estimate_normals, fit_lambertian, fit_lambertian_robust
from photostereo.evaluate import evaluate_normals
from photostereo.io import load_stack


def lit_sphere_scene(**kw):
    """A sphere cropped to normals within 40 deg of the view: every light sees every pixel."""
    surf = sy.sphere((64, 64))
    cut = np.degrees(np.arccos(np.clip(surf.normals[..., 2], -1, 1))) < 40
    surf = sy.Surface(np.where(cut, surf.height, np.nan), np.where(cut[..., None], surf.normals, np.nan), cut)
    return sy.render(surf, sy.grid_lights(), albedo=0.7, **kw)


def test_exact_on_noise_free_renders_without_shadows():
    stack = lit_sphere_scene().to_stack()
    for model in ("lambertian", "lambertian-robust"):
        est = estimate_normals(stack, model)
        stats = evaluate_normals(est.normals, stack.normals_gt, stack.mask)
        assert stats["mean"] < 0.01, model
        assert np.allclose(est.albedo[stack.mask], 0.7, atol=1e-3)


def test_conventions_bright_side_faces_the_light():
    surf = sy.sphere((41, 41))
    for light, (dr, dc) in (([1.0, 0, 1.0], (0, 1)), ([0, 1.0, 1.0], (-1, 0))):
        scene = sy.render(surf, np.array([light]) / np.sqrt(2), albedo=1.0)
        img = scene.raw_images[0, :, :, 0].astype(float)
        r, c = np.unravel_index(np.argmax(img), img.shape)
        # +x light: brightest right of centre; +y light: brightest above centre (smaller row).
        assert (np.sign(r - 20), np.sign(c - 20)) == (dr, dc)


def test_robust_rejects_shadows_where_plain_is_biased():
    stack = sy.render(sy.sphere((64, 64)), sy.grid_lights(), albedo=0.7, shadows="cast").to_stack()
    plain = evaluate_normals(estimate_normals(stack, "lambertian").normals, stack.normals_gt, stack.mask)
    robust = evaluate_normals(estimate_normals(stack, "lambertian-robust").normals, stack.normals_gt, stack.mask)
    assert plain["mean"] > 0.5
    assert robust["mean"] < 0.05


def test_weighted_fit_agrees_with_reference_per_pixel():
    rng = np.random.default_rng(3)
    lights = sy.cone_lights(20, 50, seed=1)
    obs = rng.uniform(0, 1, (20, 30))
    valid = rng.uniform(size=(20, 30)) > 0.3
    fit = fit_lambertian(obs, lights, valid)
    for p in range(30):
        use = valid[:, p]
        ref = lsq_linear(lights[use], obs[use, p]).x
        assert np.allclose(fit.normals[p] * fit.albedo[p], ref, atol=1e-8)


def test_cardinality_and_invalid_pixels():
    lights = sy.ring_lights(5, 30)
    obs = np.ones((5, 4))
    valid = np.ones((5, 4), bool)
    valid[:3, 1] = False  # two observations left: underdetermined
    fit = fit_lambertian_robust(obs, lights, valid)
    assert fit.normals.shape == (4, 3) and fit.albedo.shape == (4,)
    assert list(fit.valid) == [True, False, True, True]
    assert np.isnan(fit.normals[1]).all()
    with pytest.raises(PhotostereoError, match="lights: dimension 0"):
        fit_lambertian(obs, lights[:4])
    with pytest.raises(PhotostereoError, match="rank-deficient"):
        fit_lambertian(obs, np.repeat(lights[:1], 5, axis=0))


@pytest.mark.realdata
def test_official_baseline_16bit_ball(data):
    stack = load_stack(data / "DiLiGenT/pmsData/ballPNG")
    est = estimate_normals(stack, "lambertian")
    assert evaluate_normals(est.normals, stack.normals_gt, stack.mask)["mean"] == pytest.approx(4.10, abs=0.01)


CROPS = {"ballPNG": 4.41, "catPNG": 8.76, "pot1PNG": 9.83, "bearPNG": 8.53, "pot2PNG": 15.86,
         "buddhaPNG": 14.90, "gobletPNG": 18.56, "readingPNG": 20.55, "cowPNG": 26.67, "harvestPNG": 31.61}


@pytest.mark.realdata
def test_official_baseline_on_the_ten_crops(data):
    means = {}
    for name, expected in CROPS.items():
        stack = load_stack(data / "DiLiGenT/pmsData_crop" / name)
        means[name] = evaluate_normals(estimate_normals(stack, "lambertian").normals, stack.normals_gt, stack.mask)["mean"]
        assert means[name] == pytest.approx(expected, abs=0.02), name
    assert np.mean(list(means.values())) == pytest.approx(15.97, abs=0.02)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("threshold", [0.0, 0.1])
def test_compiled_fit_matches_the_numpy_reference(monkeypatch, dtype, threshold):
    """The numba kernel of the per-pixel fits against their NumPy code: the same valid pixels,
    normals, albedo and residuals to rounding, with shadows, a few-light pixel and a
    degenerate one (every light the same)."""
    from photostereo.estimate import lambertian

    if lambertian._kernels is None:
        pytest.skip("numba is not installed: the NumPy path is the only one")
    stack = sy.render(sy.bumps((24, 24), count=3, amplitude=5.0, width=6.0, seed=4), sy.cone_lights(16, 50, seed=3),
                      albedo=0.7, noise=0.01, seed=2).to_stack()
    grey = stack.grey()[:, stack.mask].astype(dtype)
    valid = stack.valid_observations()[:, stack.mask].copy()
    valid[3:, 0] = False  # three observations left
    valid[2:, 1] = False  # two: invalid
    lights = np.array(stack.light_directions)
    fits = {}
    for compiled in (True, False):
        if not compiled:
            monkeypatch.setattr(lambertian, "_kernels", None)
        fits[compiled] = (fit_lambertian(grey, lights, valid),
                          fit_lambertian_robust(grey, lights, valid, shadow_threshold=threshold),
                          fit_lambertian_robust(grey, lights, valid, shadow_threshold=threshold, iterations=2))
    for fast, slow in zip(fits[True], fits[False]):
        np.testing.assert_array_equal(fast.valid, slow.valid)
        assert not fast.valid[1] and fast.valid[0]
        np.testing.assert_allclose(fast.normals, slow.normals, rtol=0, atol=1e-12)
        np.testing.assert_allclose(fast.albedo, slow.albedo, rtol=1e-12)
        np.testing.assert_allclose(fast.residual, slow.residual, rtol=1e-9, atol=1e-15)
        assert fast.info.get("used_observations") == slow.info.get("used_observations")


def test_compiled_fit_decides_the_conditioning_as_the_eigenvalues_do(monkeypatch):
    """Pixels whose four lights lie ever closer to one plane, their condition numbers from 10 to
    1e10 (around MAX_CONDITION too): the compiled fit, which settles most pixels by a bound
    (trace^3 / det) instead of the eigenvalues, keeps exactly the pixels NumPy's eigvalsh keeps."""
    from photostereo.estimate import lambertian
    from photostereo.estimate.lambertian import MAX_CONDITION

    if lambertian._kernels is None:
        pytest.skip("numba is not installed: the NumPy path is the only one")
    tilts = np.geomspace(1e-6, 0.5, 400)
    angles = np.radians([0.0, 100.0, 210.0, 300.0])
    groups = [np.column_stack((np.cos(angles), np.sin(angles), [t, -t, t, 0.3 * t])) for t in tilts]
    conds = np.array([np.linalg.cond(g.T @ g) for g in groups])
    keep = np.abs(np.log(conds / MAX_CONDITION)) > 0.01  # none within 1% of the limit itself
    lights = np.concatenate([g / np.linalg.norm(g, axis=1, keepdims=True) for g, k in zip(groups, keep) if k])
    pixels = int(keep.sum())
    valid = np.zeros((lights.shape[0], pixels), dtype=bool)
    for p in range(pixels):
        valid[4 * p:4 * p + 4, p] = True
    normal = np.array([0.1, 0.2, 0.97]) / np.linalg.norm([0.1, 0.2, 0.97])
    grey = np.abs(lights @ normal)[:, None] * np.ones(pixels)
    fast = fit_lambertian(grey, lights, valid)
    monkeypatch.setattr(lambertian, "_kernels", None)
    slow = fit_lambertian(grey, lights, valid)
    np.testing.assert_array_equal(fast.valid, slow.valid)
    assert 0 < fast.valid.sum() < pixels  # both sides of the limit are there


@pytest.mark.parametrize("weights", ["none", "flags", "weights"])
def test_compiled_channel_albedo_matches_the_numpy_reference(monkeypatch, weights):
    from photostereo.estimate import channel_albedo, lambertian

    if lambertian._kernels is None:
        pytest.skip("numba is not installed: the NumPy path is the only one")
    rng = np.random.default_rng(5)
    colour = rng.uniform(0.0, 1.0, (12, 300, 3)).astype(np.float32)
    shading = rng.uniform(0.0, 1.0, (300, 12)).T  # a transposed view, as the rough models give it
    shading[:, :5] = 0.0  # no shading: NaN
    used = {"none": None, "flags": rng.random((12, 300)) > 0.3, "weights": rng.uniform(0.0, 1.0, (12, 300))}[weights]
    fast = channel_albedo(colour, shading, used)
    monkeypatch.setattr(lambertian, "_kernels", None)
    slow = channel_albedo(colour, shading, used)
    assert np.isnan(fast[:5]).all() and np.isfinite(fast[5:]).all()
    np.testing.assert_allclose(fast, slow, rtol=1e-12)


# ------------------------------------------------ the baseline's clip at 1, warned


def _scaled_float_stack(scale):
    """A sphere's 16-bit render as float images times ``scale`` (full scale 1): above 1 where scale > 1."""
    from photostereo.stack import ImageStack

    scene = sy.render(sy.sphere((40, 40)), sy.grid_lights(6, 4), albedo=0.8, noise=0.002, seed=3)
    floats = scene.raw_images.astype(np.float32) / np.float32(65535.0) * np.float32(scale)
    return ImageStack.from_arrays(floats, scene.light_directions, scene.mask), scene


def test_the_baseline_warns_when_its_clip_at_1_takes_a_material_share():
    """The official baseline clips the grey values at 1, as DiLiGenT defines it, float images too:
    x100 that took this sphere from 1.6 deg to 33 deg without a word. Now it says so, once, in one line,
    with the count (the same in bands); unscaled, nothing is clipped and nothing is said."""
    import warnings

    from photostereo.errors import PhotostereoWarning
    from photostereo.tiles import estimate_in_tiles

    stack, scene = _scaled_float_stack(1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", PhotostereoWarning)
        assert estimate_normals(stack, "lambertian").info["clipped_observations"] == 0
        assert estimate_in_tiles(stack, "lambertian", rows=7).info["clipped_observations"] == 0
    stack, scene = _scaled_float_stack(100.0)
    from photostereo.conventions import to_grey

    over = int((to_grey(stack.images[:, stack.mask], clip=False) > 1).sum())
    total = stack.num_lights * int(stack.mask.sum())
    assert over > 0.5 * total
    for estimate in (lambda: estimate_normals(stack, "lambertian"),
                     lambda: estimate_in_tiles(stack, "lambertian", rows=7)):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            est = estimate()
        said = [str(w.message) for w in caught if issubclass(w.category, PhotostereoWarning)]
        assert est.info["clipped_observations"] == over
        assert len(said) == 1 and "\n" not in said[0]
        assert said[0].startswith(f"lambertian: {over} of {total} observations ({over / total:.1%}) are above 1")
        assert "lambertian-robust" in said[0] and "scale the images" in said[0]
        assert evaluate_normals(est.normals, scene.normals, scene.mask)["mean"] > 20.0  # what it warns of


def test_the_clip_warning_reaches_the_command_line(tmp_path, capsys):
    """16-bit images under light intensities of 0.01: divided out, the values pass 1 a hundredfold."""
    from photostereo.cli.main import main
    from photostereo.io import write_diligent

    scene = sy.render(sy.sphere((32, 32)), sy.grid_lights(6, 4), albedo=0.8)
    write_diligent(tmp_path / "dim", scene.raw_images, scene.light_directions, np.full((24, 3), 0.01), scene.mask)
    assert main(["reconstruct", str(tmp_path / "dim"), "-o", str(tmp_path / "out"), "--model", "lambertian",
                 "--quiet"]) == 0
    lines = [line for line in capsys.readouterr().err.splitlines() if "clipped at 1" in line]
    assert len(lines) == 1 and lines[0].startswith("photostereo: warning: lambertian: ")


@pytest.mark.realdata
def test_diligents_own_values_above_1_do_not_warn(data):
    """DiLiGenT's intensity-divided values pass 1 in a few observations (reading 0.082%, the most of
    the ten crops; the 16-bit ball 0.018%): the baseline clips them silently, as defined, and keeps
    its figure."""
    import warnings

    from photostereo.errors import PhotostereoWarning

    for path, clipped in (("pmsData_crop/readingPNG", 2185), ("pmsData/ballPNG", 269)):
        stack = load_stack(data / "DiLiGenT" / path)
        with warnings.catch_warnings():
            warnings.simplefilter("error", PhotostereoWarning)
            est = estimate_normals(stack, "lambertian")
        assert est.info["clipped_observations"] == clipped
    assert evaluate_normals(est.normals, stack.normals_gt, stack.mask)["mean"] == pytest.approx(4.096129840418703,
                                                                                               abs=1e-12)
