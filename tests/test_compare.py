"""Comparing models on one stack: the ranking on rough and smooth scenes, the residual, the CLI's files."""

import argparse
import json

import numpy as np
import pytest

from photostereo import synthetic
from photostereo.comparison import (
    compare_models,
    default_held_out_light,
    drop_light,
    grey_albedo,
    rms_prediction_error,
)
from photostereo.errors import PhotostereoError, PhotostereoWarning

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
SIGMA = 0.5


def rough_scene(roughness=SIGMA, model="oren-nayar", size=36, seed=0):
    surface = synthetic.sphere((size, size))
    return synthetic.render(surface, synthetic.grid_lights(4, 3), model=model, roughness=roughness,
                            albedo=synthetic.textured_albedo((size, size), 3, seed=seed), noise=0.001, seed=seed)


@pytest.fixture(scope="module")
def rough_stack():
    return rough_scene().to_stack()


@pytest.fixture(scope="module")
def rough_comparison(rough_stack):
    return compare_models(rough_stack, ["lambertian", "oren-nayar"], budgets=(2,))


def test_rough_scene_ranks_oren_nayar_ahead_of_lambertian(rough_comparison):
    c = rough_comparison
    assert c.metric == "mean_angular_error_deg"
    assert c.ranking() == ["oren-nayar", "lambertian"]
    lam, on = c.runs
    assert on.error_stats["mean"] < 0.5 < 3.0 < lam.error_stats["mean"]
    assert on.rms_residual < 0.25 * lam.rms_residual
    assert on.roughness == pytest.approx(SIGMA, abs=0.05) and on.roughness_unit == "sigma_rad"
    assert lam.roughness is None and lam.roughness_unit is None
    held = c.held_out
    assert held.rms["oren-nayar"] < 0.5 * held.rms["lambertian"]
    rows = {row["model"]: row for row in c.rows()}
    assert rows["oren-nayar"]["rank"] == 1 and rows["lambertian"]["rank"] == 2
    assert rows["oren-nayar"]["angular_error_mean"] == on.error_stats["mean"]
    assert rows["oren-nayar"]["timings_s"]["wall"] > 0


def test_speed_accuracy_has_a_point_per_model_and_budget(rough_comparison):
    points = rough_comparison.speed_accuracy
    assert [(p["model"], p["max_iter"]) for p in points] == [("lambertian", None), ("oren-nayar", None), ("oren-nayar", 2)]
    assert all(p["seconds"] > 0 and np.isfinite(p["value"]) for p in points)
    # The default run is the main run: same metric value.
    assert points[1]["value"] == rough_comparison.runs[1].error_stats["mean"]


def test_held_out_light_is_predicted_not_fitted(rough_stack, rough_comparison):
    held = rough_comparison.held_out
    assert held.index == default_held_out_light(rough_stack.light_directions)
    assert held.light_direction[2] == rough_stack.light_directions[:, 2].min()
    np.testing.assert_allclose(held.real[rough_stack.mask], rough_stack.grey()[held.index][rough_stack.mask],
                               rtol=1e-6)
    assert set(held.renders) == {"lambertian", "oren-nayar"}
    assert np.isnan(held.real[~rough_stack.mask]).all()


def test_lambertian_scene_is_no_worse_for_oren_nayar():
    """On a Lambertian surface (attached shadows excluded) the rough model finds sigma near 0 and keeps the normals."""
    stack = rough_scene(roughness=0.0, model="lambertian", size=28).to_stack()
    c = compare_models(stack, ["lambertian-robust", "oren-nayar"], budgets=(), held_out=None)
    lam, on = c.runs
    assert lam.error_stats["mean"] < 0.3 and on.error_stats["mean"] < 0.3
    assert on.roughness < 0.1
    assert c.held_out is None and len(c.speed_accuracy) == 2


def test_without_ground_truth_the_residual_ranks(rough_stack):
    import dataclasses

    blind = dataclasses.replace(rough_stack, normals_gt=None)
    c = compare_models(blind, ["lambertian-robust", "oren-nayar"], budgets=(), held_out=None)
    assert c.metric == "rms_residual"
    assert c.ranking() == ["oren-nayar", "lambertian-robust"]
    assert all(run.error is None for run in c.runs)
    assert "angular_error_mean" not in c.rows()[0]


def test_residual_of_the_true_surface_is_the_noise_level():
    """Reference: prediction from the ground truth itself misses only by the added noise."""
    from photostereo.estimate import NormalEstimate, masked_observations

    scene = rough_scene()
    stack = scene.to_stack()
    truth = NormalEstimate(normals=scene.normals.astype(np.float32), albedo=scene.albedo.astype(np.float32),
                           valid=stack.mask, residual=np.zeros(stack.shape, np.float32),
                           roughness=scene.roughness.astype(np.float32))
    grey, usable = masked_observations(stack)
    pixels = np.arange(int(stack.mask.sum()))
    rms = rms_prediction_error("oren-nayar", truth, stack.mask, grey.astype(np.float64), usable,
                               stack.light_directions, pixels)
    # noise 0.001 per channel; grey is a weighted sum of three channels, plus 16-bit rounding.
    assert 0.0003 < rms < 0.0012
    wrong = rms_prediction_error("lambertian", truth, stack.mask, grey.astype(np.float64), usable,
                                 stack.light_directions, pixels)
    assert wrong > 10 * rms


@pytest.mark.parametrize("model", ["eon", "oren-nayar-full"])
def test_the_models_not_linear_in_albedo_predict_their_own_fit(model):
    """predict scaled the shading of a white surface (albedo 1, no exposure) by the albedo,
    so a noise-free render these models fit to a residual of 4e-6 was given an RMS residual
    of 0.020 (eon) and 0.015 (oren-nayar-full) in compare's table."""
    from photostereo.estimate import estimate_normals, masked_observations

    scene = synthetic.render(synthetic.sphere((32, 32)), synthetic.cone_lights(12, 40.0), model=model,
                             roughness=0.5, albedo=0.7)
    stack = scene.to_stack()
    grey, usable = masked_observations(stack)
    estimate = estimate_normals(stack, model)
    assert estimate.info["roughness"] == pytest.approx(0.5, abs=1e-3)
    pixels = np.flatnonzero(estimate.valid[stack.mask])
    rms = rms_prediction_error(model, estimate, stack.mask, grey, usable, stack.light_directions, pixels)
    assert rms < 1e-4


def test_grey_albedo_uses_bt601():
    np.testing.assert_allclose(grey_albedo(np.array([[1.0, 0.0, 0.0], [0.5, 0.5, 0.5]])), [0.2989, 0.49995])
    np.testing.assert_allclose(grey_albedo(np.array([[0.3]])), [0.3])


def test_drop_light(rough_stack):
    reduced = drop_light(rough_stack, 3)
    assert reduced.num_lights == rough_stack.num_lights - 1
    np.testing.assert_array_equal(np.delete(rough_stack.light_directions, 3, axis=0), reduced.light_directions)
    np.testing.assert_array_equal(np.delete(rough_stack.images, 3, axis=0), reduced.images)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"models": []}, "at least one model"),
        ({"models": ["lambertian", "phong"]}, "'phong'"),
        ({"models": ["lambertian", "lambertian"]}, "once"),
        ({"models": ["oren-nayar"], "budgets": (0,)}, "budgets"),
        ({"models": ["lambertian"], "held_out": 99}, "held_out"),
    ],
)
def test_bad_input_is_named(rough_stack, kwargs, match):
    with pytest.raises(PhotostereoError, match=match):
        compare_models(rough_stack, **kwargs)


def cli(argv):
    from photostereo.cli import compare

    parser = argparse.ArgumentParser(prog="photostereo")
    compare.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.func(args)


def test_cli_writes_tables_and_valid_figures(tmp_path):
    import cv2

    stack_dir = synthetic.write_scene(rough_scene(size=28), tmp_path / "stack")
    out = tmp_path / "out"
    assert cli(["compare", str(stack_dir), "-o", str(out), "--models", "lambertian,oren-nayar",
                "--budgets", "2", "--quiet"]) == 0
    expected = {"comparison.json", "comparison.md", "normals.png", "angular_error.png", "residual.png",
                "roughness.png", "held_out_light.png", "speed_accuracy.png"}
    assert {p.name for p in out.iterdir()} == expected
    for png in out.glob("*.png"):
        data = png.read_bytes()
        assert data[:8] == PNG_SIGNATURE, png.name
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert image is not None and image.std() > 10, png.name
    report = json.loads((out / "comparison.json").read_text())
    assert report["ranking"] == ["oren-nayar", "lambertian"]
    assert report["ranking_metric"] == "mean_angular_error_deg"
    assert [row["model"] for row in report["models"]] == ["lambertian", "oren-nayar"]
    assert len(report["speed_accuracy"]) == 3
    markdown = (out / "comparison.md").read_text()
    assert "| 1 | oren-nayar |" in markdown and "| 2 | lambertian |" in markdown
    assert "![speed_accuracy.png](speed_accuracy.png)" in markdown

    with pytest.raises(PhotostereoError, match="not empty"):
        cli(["compare", str(stack_dir), "-o", str(out), "--models", "lambertian", "--quiet"])
    with pytest.raises(PhotostereoError, match="--held-out"):
        cli(["compare", str(stack_dir), "-o", str(tmp_path / "o2"), "--held-out", "13", "--quiet"])
    with pytest.raises(PhotostereoError, match="--budgets"):
        cli(["compare", str(stack_dir), "-o", str(tmp_path / "o3"), "--budgets", "two", "--quiet"])


def test_auto_is_compared_with_the_model_it_chose(rough_stack):
    c = compare_models(rough_stack, ["lambertian", "auto"], budgets=())
    lam, auto = c.runs
    chosen = auto.estimate.info["model"]
    assert chosen != "auto" and auto.model == "auto"
    assert np.isfinite(auto.rms_residual) and auto.rms_residual < 0.5 * lam.rms_residual
    assert c.held_out.rms["auto"] < 0.5 * c.held_out.rms["lambertian"]
    assert c.ranking() == ["auto", "lambertian"]


def test_ties_share_a_rank_and_say_so():
    from photostereo.comparison import RANK_DIGITS, Comparison, ModelRun

    def run(model, rms):
        return ModelRun(model=model, estimate=type("E", (), {"valid": np.ones(3, bool)})(), error=None,
                        error_stats=None, rms_residual=rms, roughness=None, roughness_unit=None, timings={})

    # Three models at 0.01789 to RANK_DIGITS digits, as on rock, and one worse.
    c = Comparison(runs=[run("lambertian", 0.0201), run("lambertian-robust", 0.017891),
                         run("oren-nayar", 0.017893), run("fujii", 0.0178904)], held_out=None)
    assert RANK_DIGITS == 4
    assert c.ranks() == {"lambertian": 4, "lambertian-robust": 1, "oren-nayar": 1, "fujii": 1}
    assert c.ranking() == ["lambertian-robust", "oren-nayar", "fujii", "lambertian"]
    rows = {row["model"]: row for row in c.rows()}
    assert rows["oren-nayar"]["tied_with"] == ["lambertian-robust", "fujii"] and rows["lambertian"]["tied_with"] == []


def test_held_out_rms_has_one_definition(rough_stack, rough_comparison, monkeypatch, tmp_path):
    from photostereo import figures
    from photostereo.comparison import held_out_rms

    held = rough_comparison.held_out
    usable = rough_stack.valid_observations()[held.index]
    assert (~usable & rough_stack.mask).any()  # the definitions used to differ on these
    for model, render in held.renders.items():
        # The figure's formula, over what it is given, is the table's figure.
        assert np.sqrt(np.nanmean((render - held.real) ** 2)) == pytest.approx(held.rms[model], rel=1e-12)
        assert held.rms[model] == held_out_rms(held.real, render)
        assert int(np.isfinite(render).sum()) == held.scored_pixels
        assert not np.isfinite(render[~usable]).any()
    shown = []

    def spy(real, render):
        shown.append(held_out_rms(real, render))
        return shown[-1]

    monkeypatch.setattr(figures, "held_out_rms", spy)
    figures.plot_relighting(held.real, held.renders, tmp_path / "held.png", held.light_direction,
                            mask=rough_stack.mask)
    assert shown == pytest.approx(list(held.rms.values()), rel=1e-12)


def test_cli_checks_every_option_before_reading_the_stack(tmp_path):
    missing = str(tmp_path / "no-such-stack")
    with pytest.raises(PhotostereoError, match=r"^--models: unknown model 'phong'"):
        cli(["compare", missing, "-o", str(tmp_path / "o"), "--models", "lambertian,phong", "--quiet"])
    with pytest.raises(PhotostereoError, match=r"^--budgets: .*at least 1"):
        cli(["compare", missing, "-o", str(tmp_path / "o"), "--budgets", "0", "--quiet"])
    with pytest.raises(PhotostereoError, match=r"^--held-out"):
        cli(["compare", missing, "-o", str(tmp_path / "o"), "--held-out", "first", "--quiet"])


def test_cli_compares_auto(tmp_path, capsys):
    stack_dir = synthetic.write_scene(rough_scene(size=24), tmp_path / "stack")
    out = tmp_path / "out"
    assert cli(["compare", str(stack_dir), "-o", str(out), "--models", "lambertian,auto", "--budgets", ""]) == 0
    report = json.loads((out / "comparison.json").read_text())
    assert report["ranking"] == ["auto", "lambertian"] and "share a rank" in report["notes"]["rank"]
    assert "1. auto" in capsys.readouterr().err


def test_cli_warns_when_the_models_fit_the_ground_truth_far_better_mirrored(tmp_path):
    """Ground truth saved with y down beside y-up lights: before, `compare` ranked the models by
    mean errors of 53.7 deg on a sphere they fit exactly, and said nothing; now it warns that
    the best model's normals, n_y negated, score 0 deg (the figures stay as measured)."""
    import scipy.io

    scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(6, polar_deg=45.0), albedo=0.6)
    stack_dir = synthetic.write_scene(scene, tmp_path / "stack")
    truth = scipy.io.loadmat(stack_dir / "Normal_gt.mat")["Normal_gt"]
    scipy.io.savemat(stack_dir / "Normal_gt.mat", {"Normal_gt": truth * [1.0, -1.0, 1.0]})
    out = tmp_path / "out"
    with pytest.warns(PhotostereoWarning) as warned:
        assert cli(["compare", str(stack_dir), "-o", str(out), "--models", "lambertian-robust", "--budgets", "",
                    "--held-out", "none", "--quiet"]) == 0
    said = [str(w.message) for w in warned if issubclass(w.category, PhotostereoWarning)]
    assert len(said) == 1 and "Normal_gt.mat" in said[0] and "lambertian-robust" in said[0], said
    assert "with n_y negated (mean 0.00 deg" in said[0]
    assert json.loads((out / "comparison.json").read_text())["models"][0]["angular_error_mean"] > 50


def test_cli_says_how_many_mask_pixels_have_no_ground_truth(tmp_path):
    """A --mask wider than the ground truth: every model's angular error scores the pixels
    without truth 90 deg (the DiLiGenT protocol), which comparison.json and .md did not say
    (a 24x24 sphere under the whole image: 208 of 576 pixels). Now ``pixels_without_truth``."""
    import cv2

    scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(6, polar_deg=45.0), albedo=0.6)
    stack_dir = synthetic.write_scene(scene, tmp_path / "stack")
    cv2.imwrite(str(tmp_path / "all.png"), np.full((24, 24), 255, np.uint8))
    without = int((np.linalg.norm(np.nan_to_num(scene.normals), axis=2) == 0).sum())
    for mask, expected in ((["--mask", str(tmp_path / "all.png")], without), ([], 0)):
        out = tmp_path / f"out{expected}"
        assert cli(["compare", str(stack_dir), "-o", str(out), "--models", "lambertian", "--budgets", "",
                    "--held-out", "none", "--quiet", *mask]) == 0
        report = json.loads((out / "comparison.json").read_text())
        assert report["pixels_without_truth"] == expected
        said = f"{expected} mask pixels have no ground truth" in (out / "comparison.md").read_text()
        assert said == (expected > 0)
    assert without == 208


def test_cli_checks_the_image_light_pairing_as_reconstruct_does(tmp_path):
    """Lights listed in plain-text order of img_1 ... img_16: `reconstruct` warns with both
    residuals, but `compare` ran no pairing check and ranked the models on mis-paired images
    without a word. Now it warns as reconstruct does and comparison.json holds the check."""
    from tests.test_folders_and_needles import _generic_copy

    scene = synthetic.render(synthetic.bumps((32, 32)), synthetic.grid_lights(4, 4), albedo=0.6, bit_depth=8)
    diligent = synthetic.write_scene(scene, tmp_path / "diligent")
    plain = sorted(range(16), key=lambda i: f"img_{i + 1}.png")
    _generic_copy(diligent, tmp_path / "plain", order=plain)
    out = tmp_path / "out"
    with pytest.warns(PhotostereoWarning, match=r"plain-text order .*median residual"):
        assert cli(["compare", str(tmp_path / "plain"), "-o", str(out), "--models", "lambertian-robust",
                    "--budgets", "", "--held-out", "none", "--quiet"]) == 0
    check = json.loads((out / "comparison.json").read_text())["source"]["pairing"]["check"]
    assert check["plain_text_order_fits_better"]


def test_cli_report_says_over_what_its_held_out_and_roughness_figures_are(tmp_path):
    """comparison.json gave the held-out RMS without the number of pixels it is over (computed,
    HeldOutLight.scored_pixels, but not written), and a roughness per model without saying it
    is a median over the model's valid pixels; the Markdown header said 'roughness'."""
    stack_dir = synthetic.write_scene(rough_scene(size=24), tmp_path / "stack")
    out = tmp_path / "out"
    assert cli(["compare", str(stack_dir), "-o", str(out), "--models", "lambertian,oren-nayar",
                "--budgets", "", "--roughness-mode", "pixel", "--quiet"]) == 0
    report = json.loads((out / "comparison.json").read_text())
    held = report["held_out_light"]
    assert 0 < held["scored_pixels"] <= report["pixels"]
    assert "median" in report["notes"]["roughness"] and "valid pixels" in report["notes"]["roughness"]
    markdown = (out / "comparison.md").read_text()
    assert "| median roughness |" in markdown and "Roughness: " + report["notes"]["roughness"] in markdown


def test_options_for_the_rough_models_reach_them_and_spare_the_others(rough_stack):
    """estimate_normals refuses roughness_mode="pixel" and roughness_evidence=False for a Lambertian
    model (it would ignore them); compare_models gives each model only the options it takes."""
    from photostereo.estimate import estimate_normals

    c = compare_models(rough_stack, ["lambertian-robust", "oren-nayar"], held_out=None, budgets=(),
                       estimate_options={"roughness_mode": "pixel"})
    lam, on = c.runs
    assert np.array_equal(lam.estimate.normals, estimate_normals(rough_stack, "lambertian-robust").normals,
                          equal_nan=True)
    assert on.estimate.roughness[rough_stack.mask].std() > 0  # one per pixel (one for the scene: std 0)
    c = compare_models(rough_stack, ["lambertian", "oren-nayar"], held_out=None, budgets=(),
                       estimate_options={"roughness_evidence": False})
    assert "roughness_evidence" not in c.runs[1].estimate.info  # the rule was not applied


def test_budgets_rerun_only_the_models_that_iterate(rough_stack):
    """lambertian+specular takes no iteration limit (estimate_normals refuses max_iter for it): it
    was re-run at each budget all the same, the limit ignored, a point per budget of the one fit."""
    c = compare_models(rough_stack, ["lambertian+specular", "oren-nayar"], held_out=None, budgets=(2,))
    assert [(p["model"], p["max_iter"]) for p in c.speed_accuracy] == [
        ("lambertian+specular", None), ("oren-nayar", None), ("oren-nayar", 2)]


@pytest.mark.parametrize("models,options,refused", [
    ("lambertian", ["--roughness-mode", "pixel"], "--roughness-mode pixel"),
    ("lambertian,auto", ["--roughness-mode", "scene"], "--roughness-mode scene"),
    ("lambertian,lambertian-robust", ["--budgets", "1,2"], "--budgets 1,2"),
])
def test_cli_refuses_an_option_that_no_model_of_the_list_takes(tmp_path, models, options, refused):
    """``--models lambertian --roughness-mode pixel --budgets 1,2`` ran as ``--models lambertian``:
    compare_models passes each model only the options it takes, so one that none takes was
    dropped with nothing said (comparison.json does not record it). Refused now, before the stack is read."""
    missing = str(tmp_path / "no-such-stack")
    with pytest.raises(PhotostereoError, match=rf"^{refused}: no model of --models {models} takes it \(only oren-nayar"):
        cli(["compare", missing, "-o", str(tmp_path / "o"), "--models", models, *options, "--quiet"])


def test_cli_keeps_the_options_where_one_model_takes_them(tmp_path):
    stack_dir = synthetic.write_scene(rough_scene(size=16), tmp_path / "stack")
    out = tmp_path / "out"
    assert cli(["compare", str(stack_dir), "-o", str(out), "--models", "lambertian,oren-nayar", "--budgets", "2",
                "--roughness-mode", "pixel", "--held-out", "none", "--quiet"]) == 0
    points = json.loads((out / "comparison.json").read_text())["speed_accuracy"]
    assert [(p["model"], p["max_iter"]) for p in points] == [("lambertian", None), ("oren-nayar", None),
                                                             ("oren-nayar", 2)]
    assert cli(["compare", str(stack_dir), "-o", str(tmp_path / "o2"), "--models", "lambertian", "--budgets", "",
                "--held-out", "none", "--quiet"]) == 0  # '' asks for no budgets: nothing to refuse


def test_cli_on_three_lights_says_to_give_held_out_none(tmp_path):
    """A stack of 3 lights (the fewest a normal needs) under the default ``--held-out auto``
    stopped with ``held_out: needs at least 4 lights, the stack has 3``: the Python keyword, not
    the option, and not how to run it. Now the option and ``--held-out none``, which runs."""
    scene = synthetic.render(synthetic.sphere((16, 16)), synthetic.ring_lights(3, polar_deg=45.0), albedo=0.6)
    stack_dir = synthetic.write_scene(scene, tmp_path / "stack")
    for given in ([], ["--held-out", "2"]):
        with pytest.raises(PhotostereoError, match=r"^--held-out (auto|2): .* at least 4 lights, this one has 3; "
                                                   r"give --held-out none$"):
            cli(["compare", str(stack_dir), "-o", str(tmp_path / "o"), "--models", "lambertian", "--budgets", "",
                 *given, "--quiet"])
    assert cli(["compare", str(stack_dir), "-o", str(tmp_path / "o"), "--models", "lambertian", "--budgets", "",
                "--held-out", "none", "--quiet"]) == 0
