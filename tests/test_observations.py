"""Per-pixel rank trimming of the observations (photostereo.estimate.observations)."""

import json

import numpy as np
import pytest

from photostereo import synthetic
from photostereo.errors import PhotostereoError
from photostereo.estimate import estimate_normals
from photostereo.estimate.observations import DEFAULT_TRIM, MIN_KEPT, rank_trim, rank_trim_reference
from photostereo.evaluate import angular_error


def random_observations(k=20, p=300, seed=0):
    rng = np.random.default_rng(seed)
    values = rng.uniform(0, 1, (k, p)).astype(np.float32)
    values[rng.uniform(size=(k, p)) < 0.1] = 0.5  # ties
    usable = rng.uniform(size=(k, p)) > 0.3
    usable[:, :5] = False  # pixels with too few usable observations
    usable[:4, :5] = True
    return values, usable


@pytest.mark.parametrize("trim", [(0.1, 0.5), (0.0, 0.3), (0.25, 0.0), (0.45, 0.45)])
def test_fast_trimming_agrees_with_the_reference(trim):
    values, usable = random_observations()
    assert np.array_equal(rank_trim(values, usable, trim), rank_trim_reference(values, usable, trim))


def test_trimming_drops_the_stated_counts_from_each_end():
    values, usable = random_observations(seed=1)
    kept = rank_trim(values, usable, (0.1, 0.5))
    assert not (kept & ~usable).any()
    n = usable.sum(axis=0)
    expected = n - np.floor(0.1 * n) - np.floor(0.5 * n)
    enough = expected >= MIN_KEPT
    assert np.array_equal(kept.sum(axis=0)[enough], expected[enough])
    assert np.array_equal(kept[:, ~enough], usable[:, ~enough])  # too few: all usable kept
    for pixel in np.flatnonzero(enough)[:50]:
        inside = values[kept[:, pixel], pixel]
        dropped = values[usable[:, pixel] & ~kept[:, pixel], pixel]
        brighter = dropped[dropped > inside.max()]
        darker = dropped[dropped < inside.min()]
        assert brighter.size + darker.size + np.isin(dropped, [inside.min(), inside.max()]).sum() == dropped.size


@pytest.mark.parametrize("trim", [(0.6, 0.5), (-0.1, 0.2), (0.1,), "ab", (0.1, 1.0)])
def test_bad_fractions_are_named(trim):
    values, usable = random_observations()
    with pytest.raises(PhotostereoError, match="trim"):
        rank_trim(values, usable, trim)


def test_highlights_that_bias_robust_lambertian_are_trimmed_away():
    surface = synthetic.sphere((64, 64))
    lights = synthetic.grid_lights(cols=8, rows=5, max_polar_deg=50.0)
    scene = synthetic.render(surface, lights, specular=0.6, shininess=30.0, noise=0.002, seed=2)
    stack = scene.to_stack()
    errors = {}
    for name, trim in (("robust", None), ("trimmed", DEFAULT_TRIM)):
        est = estimate_normals(stack, "lambertian-robust", trim=trim)
        errors[name] = float(np.nanmean(angular_error(est.normals, stack.normals_gt, stack.mask)[stack.mask]))
    assert errors["trimmed"] < 0.5 * errors["robust"]
    est = estimate_normals(stack, "lambertian-robust", trim=DEFAULT_TRIM)
    assert est.info["observations"]["rule"] == "rank_trim"
    assert est.info["observations"]["mean_kept"] < 0.6 * stack.num_lights


def test_the_official_baseline_refuses_trimming():
    scene = synthetic.render(synthetic.sphere((16, 16)), synthetic.grid_lights(4, 3))
    with pytest.raises(PhotostereoError, match="trim: the official 'lambertian' baseline"):
        estimate_normals(scene.to_stack(), "lambertian", trim=DEFAULT_TRIM)


def test_reconstruct_trim_option(tmp_path, capsys):
    from photostereo.cli.main import main

    surface = synthetic.sphere((40, 40))
    scene = synthetic.render(surface, synthetic.grid_lights(cols=8, rows=5, max_polar_deg=50.0),
                             specular=0.6, shininess=30.0, noise=0.002, seed=2)
    folder = synthetic.write_scene(scene, tmp_path / "stack")
    errors = {}
    for name, extra in (("plain", []), ("trimmed", ["--trim"])):
        assert main(["reconstruct", str(folder), "-o", str(tmp_path / name), "--model", "lambertian-robust",
                     "--quiet", *extra]) == 0
        errors[name] = json.loads((tmp_path / name / "report.json").read_text())["errors_deg"]["mean"]
    report = json.loads((tmp_path / "trimmed" / "report.json").read_text())
    assert report["estimation"]["observations"]["darkest"] == 0.1
    assert errors["trimmed"] < 0.5 * errors["plain"]
    capsys.readouterr()
    for bad, words in ((["--trim", "0.6,0.5"], "--trim: fractions must lie"), (["--trim", "x"], "--trim: expected"),
                       (["--trim", "--model", "lambertian"], "--trim: the official"),
                       (["--trim", "--tile-rows", "8"], "--trim: not available")):
        assert main(["reconstruct", str(folder), "-o", str(tmp_path / "bad"), *bad]) == 2
        err = capsys.readouterr().err
        assert words in err and len(err.strip().splitlines()) == 1
        assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize("model", ["lambertian-robust", "auto", "banded lambertian-robust"])
def test_three_lights_leave_pixels_lit_by_fewer_invalid_not_wrong(model):
    """Under 3 lights every fit reproduces its 3 observations exactly, so no residual tells a
    shadow's noise from light: above 1/512 of the pixel's brightest it was fitted as light, and
    104 pixels lit by 1 or 2 of the lights were valid, 13.3 deg off on average (35.6 at worst).
    The loader's fixed dark level (1/255 of full scale) decides there, as for the rough models."""
    from photostereo.tiles import estimate_in_tiles

    lights = synthetic.ring_lights(3, polar_deg=45.0)
    scene = synthetic.render(synthetic.sphere((48, 48)), lights, albedo=0.5, noise=0.001, seed=0)
    stack = scene.to_stack()
    estimate = (estimate_in_tiles(stack, "lambertian-robust", rows=10) if model.startswith("banded")
                else estimate_normals(stack, model))
    inside = stack.mask
    lit = (scene.normals[inside] @ lights.T > 0).sum(axis=1)
    valid = estimate.valid[inside]
    assert not valid[lit < 3].any()
    assert valid[lit == 3].mean() > 0.98  # 869 of 878: grazing light under 1/255 leaves a few invalid
    assert np.nanmax(angular_error(estimate.normals, scene.normals, estimate.valid & inside)) < 1.0
