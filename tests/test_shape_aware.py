"""Tests of the shape-aware loop (photostereo.pipeline.reconstruct(shape_aware=...)), the estimator's
``exclude=`` and ``photostereo reconstruct --shape-aware``."""

import json
from dataclasses import replace

import numpy as np
import pytest

from photostereo import synthetic as sy
from photostereo.cli.main import main
from photostereo.errors import PhotostereoError
from photostereo.estimate import estimate_normals
from photostereo.pipeline import held_out_light_error, reconstruct

LIGHTS = np.concatenate([sy.ring_lights(8, 30.0), sy.ring_lights(8, 55.0, 22.5)])


@pytest.fixture(scope="module")
def grey_shadows():
    """Bumps whose cast shadows are filled to a third of the lit value (as light from the rest of a
    scene would fill them), so the shadowed observations are not dark and a single pass fits them."""
    surface = sy.bumps((48, 48), count=6, amplitude=12.0, width=6.0, seed=2)
    lit = sy.render(surface, LIGHTS, albedo=0.7, shadows="attached")
    cast = sy.render(surface, LIGHTS, albedo=0.7, shadows="cast")
    raw = np.round(cast.raw_images + (lit.raw_images.astype(float) - cast.raw_images) / 3).astype(np.uint16)
    shadowed = sy.cast_shadow_masks(surface.height, LIGHTS, surface.mask)
    return replace(cast, raw_images=raw).to_stack(), shadowed


def test_the_loop_removes_the_error_of_grey_cast_shadows_that_one_pass_keeps(grey_shadows):
    stack, _ = grey_shadows
    once = reconstruct(stack, "lambertian-robust", make_mesh=False)
    aware = reconstruct(stack, "lambertian-robust", make_mesh=False, shape_aware="shadows")
    once_far, aware_far = (r.error[stack.mask] > 5.0 for r in (once, aware))
    assert once.error_stats["mean"] > 0.5 and once_far.mean() > 0.03  # one pass is off where shadows are
    assert aware.error_stats["mean"] < 0.1 * once.error_stats["mean"]
    assert aware_far.mean() < 0.1 * once_far.mean()
    info = aware.estimate.info["shape_aware"]
    assert info["converged"] and 2 <= len(info["passes"]) <= 4
    assert info["passes"][-1]["normal_change_deg"] < 0.25
    assert 0.01 < info["passes"][1]["cast_shadowed_fraction"] < 0.2
    assert "shape_aware" in aware.timings


def test_subtracting_interreflections_a_scene_lacks_raises_the_residual(grey_shadows):
    # The scene has no interreflected light: the residual says that subtracting some does not pay.
    stack, _ = grey_shadows
    shadows = reconstruct(stack, "lambertian-robust", make_mesh=False, shape_aware="shadows")
    both = reconstruct(stack, "lambertian-robust", make_mesh=False, shape_aware="shadows+interreflections")
    last = [r.estimate.info["shape_aware"]["passes"][-1] for r in (shadows, both)]
    assert last[1]["interreflected_fraction"] > 0.01 and last[0]["interreflected_fraction"] == 0.0
    assert last[1]["residual"] > 10 * last[0]["residual"]


def test_exclude_leaves_the_given_observations_out(grey_shadows):
    stack, shadowed = grey_shadows
    plain = estimate_normals(stack, "lambertian-robust")
    oracle = estimate_normals(stack, "lambertian-robust", exclude=shadowed)
    error = sy_error(oracle, stack)
    assert error.mean() < 0.01 < sy_error(plain, stack).mean()


def sy_error(est, stack):
    from photostereo.evaluate import angular_error

    return angular_error(est.normals, stack.normals_gt, stack.mask)[stack.mask]


def test_wrong_use_names_the_argument(grey_shadows):
    stack, shadowed = grey_shadows
    with pytest.raises(PhotostereoError, match="exclude"):
        estimate_normals(stack, "lambertian-robust", exclude=shadowed[:3])
    with pytest.raises(PhotostereoError, match="exclude: the official 'lambertian'"):
        estimate_normals(stack, "lambertian", exclude=shadowed)
    with pytest.raises(PhotostereoError, match="shape_aware"):
        reconstruct(stack, "lambertian-robust", shape_aware="everything")
    with pytest.raises(PhotostereoError, match="shape_aware: the official"):
        reconstruct(stack, "lambertian", shape_aware="shadows")
    with pytest.raises(PhotostereoError, match="shape_aware: needs an orthographic"):
        reconstruct(stack, "lambertian-robust", shape_aware="shadows",
                    integrate_options={"K": np.array([[100.0, 0, 24], [0, 100.0, 24], [0, 0, 1]])})


def test_cli_shape_aware_reports_its_passes(tmp_path, capsys):
    folder = tmp_path / "stack"
    surface = sy.bumps((32, 32), count=4, amplitude=8.0, width=5.0, seed=1)
    sy.write_scene(sy.render(surface, LIGHTS, albedo=0.6, shadows="cast"), folder)
    out = tmp_path / "out"
    assert main(["reconstruct", str(folder), "-o", str(out), "--model", "lambertian-robust",
                 "--shape-aware", "shadows", "--quiet"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["parameters"]["shape_aware"] == "shadows"
    assert report["estimation"]["shape_aware"]["passes"][0]["pass"] == 0
    # the default is auto, which records its decision; off records nothing
    for flag, recorded in ((["--shape-aware", "off"], None), ([], {"decision"})):
        target = tmp_path / f"out{len(flag)}"
        assert main(["reconstruct", str(folder), "-o", str(target), "--model", "lambertian-robust", "--quiet",
                     *flag]) == 0
        estimation = json.loads((target / "report.json").read_text())["estimation"]
        assert (set(estimation["shape_aware"]) if "shape_aware" in estimation else None) == recorded
    assert main(["reconstruct", str(folder), "-o", str(tmp_path / "o2"), "--model", "lambertian",
                 "--shape-aware", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--shape-aware" in err and not (tmp_path / "o2").exists()


def test_held_out_lights_say_whether_each_pass_pays(grey_shadows):
    # Without truth: predicting the images of left-out lights. Leaving the grey cast shadows out
    # pays; subtracting interreflections this scene does not have costs.
    stack, _ = grey_shadows
    errors = {mode: held_out_light_error(stack, "lambertian-robust", mode, folds=2)
              for mode in (None, "shadows", "shadows+interreflections")}
    assert errors["shadows"]["rms"] < 0.7 * errors[None]["rms"]
    assert errors["shadows+interreflections"]["rms"] > errors["shadows"]["rms"]
    assert errors[None]["models"] == ["lambertian-robust"] * 2
    assert errors[None]["observations"] > 0.5 * stack.mask.sum() * stack.num_lights
    with pytest.raises(PhotostereoError, match="folds"):
        held_out_light_error(stack, "lambertian-robust", folds=1)


def test_shape_aware_auto_runs_the_passes_where_the_shape_lights_itself_and_keeps_autos_choice():
    """Our Cycles bowl: the first estimate's shape reflects 7.6% of the light onto itself, so
    shape_aware="auto" runs the passes. auto chooses Fujii on the stack as given; deciding
    again on the corrected images, it declined roughness and fitted lobes (5.09 deg after the
    passes, 1.12 before them); kept, Fujii goes to 0.70."""
    from pathlib import Path

    from photostereo.evaluate import angular_error
    from photostereo.io import load_stack
    from photostereo.pipeline import SHAPE_AWARE_MIN_BOUNCED, SHAPE_AWARE_SEEN_RANGE, shape_aware_decision

    folder = Path(__file__).parent / "data" / "gi" / "bowl"
    stack = load_stack(folder)
    truth = np.load(folder / "truth" / "normals.npy").astype(np.float64)
    first = estimate_normals(stack, "auto")
    decision = shape_aware_decision(stack, first)
    assert decision["run"] and decision["interreflected_fraction"] > 2 * SHAPE_AWARE_MIN_BOUNCED
    assert 1.5 * SHAPE_AWARE_SEEN_RANGE[0] < decision["seen_in_cast_shadows"] < SHAPE_AWARE_SEEN_RANGE[1] / 2
    aware = reconstruct(stack, make_mesh=False, shape_aware="auto").estimate
    assert aware.info["shape_aware"]["decision"] == decision and len(aware.info["shape_aware"]["passes"]) >= 2
    assert first.info["model"] == aware.info["model"] == "fujii"
    errors = [float(angular_error(est.normals, truth, stack.mask)[stack.mask].mean()) for est in (first, aware)]
    assert errors[1] < 0.75 * errors[0] and errors[1] < 1.0


def test_shape_aware_auto_gives_a_convex_object_no_pass_and_the_record_says_why():
    stack = sy.render(sy.sphere((40, 40)), LIGHTS, model="oren-nayar", roughness=0.4, albedo=0.6).to_stack()
    plain = reconstruct(stack, "oren-nayar", make_mesh=False)  # the default: auto
    decision = plain.estimate.info["shape_aware"]["decision"]
    assert not decision["run"] and decision["interreflected_fraction"] < 1e-3
    assert set(plain.estimate.info["shape_aware"]) == {"decision"}
    off = reconstruct(stack, "oren-nayar", make_mesh=False, shape_aware=None)
    assert "shape_aware" not in off.estimate.info
    np.testing.assert_array_equal(plain.estimate.normals, off.estimate.normals)
    # where the passes are impossible, auto runs none and says why; an explicit mode is an error
    baseline = reconstruct(stack, "lambertian", make_mesh=False,
                           shape_aware="auto").estimate.info["shape_aware"]["decision"]
    assert not baseline["run"] and baseline["why_not"].startswith("the official 'lambertian' baseline")


def test_a_render_without_interreflections_gets_no_pass_though_its_shape_would_light_itself():
    """Its shape would throw 3.2% of the light onto itself, but its cast shadows are black: the
    passes would subtract light that is not there (0.15 deg went to 1.34)."""
    from photostereo.pipeline import SHAPE_AWARE_MIN_BOUNCED, SHAPE_AWARE_SEEN_RANGE

    scene = sy.render(sy.bumps((45, 38), count=5, amplitude=8.0, width=6.0), sy.grid_lights(5, 3, max_polar_deg=65),
                      channels=3, albedo=sy.textured_albedo((45, 38)), shadows="cast", noise=0.002)
    decision = reconstruct(scene.to_stack(), make_mesh=False,
                           shape_aware="auto").estimate.info["shape_aware"]["decision"]
    assert decision["interreflected_fraction"] >= SHAPE_AWARE_MIN_BOUNCED
    assert decision["seen_in_cast_shadows"] < 0.5 * SHAPE_AWARE_SEEN_RANGE[0] and not decision["run"]


def test_shape_aware_auto_declines_a_shape_whose_predicted_shadows_are_lit(tmp_path):
    """bench_memory's wavy bowl, rendered without cast shadows: its shape would throw 5.2% of
    the light onto itself, but where it predicts shadow the images show 4 times the bounced
    light it predicts there: direct light, so its shadows are not to be trusted (the passes
    ran 112 s there)."""
    from benchmarks.bench_memory import write_stack
    from photostereo.io import load_stack
    from photostereo.pipeline import SHAPE_AWARE_MIN_BOUNCED, SHAPE_AWARE_SEEN_RANGE, shape_aware_decision

    write_stack(tmp_path, 256, 192, 24)
    stack = load_stack(tmp_path)
    decision = shape_aware_decision(stack, estimate_normals(stack, "lambertian-robust"))
    assert decision["interreflected_fraction"] >= SHAPE_AWARE_MIN_BOUNCED
    assert decision["seen_in_cast_shadows"] > SHAPE_AWARE_SEEN_RANGE[1] and not decision["run"]


@pytest.mark.parametrize("scene", ["bowl", "egg_crate", "grooves"])
def test_the_default_meets_issue_16s_line_on_our_gi_renders(scene):
    """The default (auto, and the shape-aware pass where the shape lights itself): at most a third
    of the official baseline's error, and at most half the pixels off by over 10 deg that auto
    without the pass leaves. When written: 0.69 / 1.36 / 2.53 deg against 6.25 / 13.29 / 16.37,
    and 0.0 / 0.0 / 0.1% against 0.4 / 5.9 / 12.1%."""
    from pathlib import Path

    from photostereo.io import load_stack

    folder = Path(__file__).parent / "data" / "gi" / scene
    stack = replace(load_stack(folder), normals_gt=np.load(folder / "truth" / "normals.npy"))
    default = reconstruct(stack, make_mesh=False)
    single = reconstruct(stack, make_mesh=False, shape_aware=None)
    baseline = reconstruct(stack, "lambertian", make_mesh=False)
    assert default.estimate.info["shape_aware"]["decision"]["run"]

    def far(result):
        return float(np.mean(~(result.error[stack.mask] <= 10.0)))

    assert default.error_stats["mean"] <= baseline.error_stats["mean"] / 3
    assert far(default) <= far(single) / 2 and far(single) > 0.003


def test_a_declined_decision_integrates_the_estimate_once(monkeypatch):
    """Where auto runs no pass, the final height is the decision's integration of the same
    normals: one solve, the same height as with the passes off."""
    import photostereo.integrate as integration

    stack = sy.render(sy.sphere((40, 40)), LIGHTS, albedo=0.6).to_stack()
    calls = []
    solve = integration.integrate
    monkeypatch.setattr(integration, "integrate", lambda *args, **kwargs: calls.append(1) or solve(*args, **kwargs))
    declined = reconstruct(stack, "lambertian-robust", make_mesh=False)
    assert declined.estimate.info["shape_aware"]["decision"]["run"] is False and len(calls) == 1
    off = reconstruct(stack, "lambertian-robust", shape_aware=None, make_mesh=False)
    assert len(calls) == 2 and np.array_equal(declined.height, off.height, equal_nan=True)


def test_where_auto_runs_the_passes_the_first_starts_from_the_decisions_height(monkeypatch):
    """auto's passes give the bits of the passes asked for by name, with no more solves: the first
    pass takes the height the decision integrated."""
    from pathlib import Path

    import photostereo.integrate as integration
    from photostereo.io import load_stack

    stack = load_stack(Path(__file__).parent / "data" / "gi" / "bowl")
    calls = []
    solve = integration.integrate
    monkeypatch.setattr(integration, "integrate", lambda *args, **kwargs: calls.append(1) or solve(*args, **kwargs))
    auto = reconstruct(stack, "lambertian-robust", make_mesh=False)
    auto_solves = len(calls)
    named = reconstruct(stack, "lambertian-robust", shape_aware="shadows+interreflections", make_mesh=False)
    assert auto.estimate.info["shape_aware"]["decision"]["run"]
    assert auto_solves == len(calls) - auto_solves == len(auto.estimate.info["shape_aware"]["passes"])
    assert np.array_equal(auto.estimate.normals, named.estimate.normals, equal_nan=True)
    assert np.array_equal(auto.height, named.height, equal_nan=True)


def test_the_passes_keep_the_record_of_autos_choice():
    """The passes fit the model auto chose, by name, so their estimate had no ``selection``: with the
    passes run, report.json lost why auto chose its model (the criteria of every candidate) and the
    CLI its summary line."""
    stack = sy.render(sy.sphere((24, 24)), sy.ring_lights(8, polar_deg=45.0), model="oren-nayar",
                      roughness=0.3).to_stack()
    first = estimate_normals(stack, "auto")
    aware = reconstruct(stack, "auto", shape_aware="shadows", make_mesh=False).estimate
    assert len(aware.info["shape_aware"]["passes"]) >= 2 and aware.info["model"] == first.info["model"]
    assert aware.info["selection"]["decision"] == first.info["selection"]["decision"]
    assert aware.info["selection"]["summary"] == first.info["selection"]["summary"]


@pytest.mark.parametrize("roughness", [0.0, 0.3])
def test_autos_own_options_are_not_passed_to_a_model_that_ignores_them(tmp_path, roughness):
    """auto takes max_iter; the passes fit the model it chose with auto's options, and one that
    does not iterate (robust Lambertian, on a smooth sphere) now refuses max_iter: the run
    stopped with an error after its first estimate."""
    stack = sy.render(sy.sphere((24, 24)), sy.ring_lights(8, polar_deg=45.0), model="oren-nayar",
                      roughness=roughness, noise=0.002, seed=1).to_stack()
    aware = reconstruct(stack, "auto", estimate_options={"max_iter": 20}, shape_aware="shadows",
                        make_mesh=False).estimate
    assert len(aware.info["shape_aware"]["passes"]) >= 2
    assert (aware.info["model"] == "lambertian-robust") == (roughness == 0.0)
    assert np.isfinite(aware.normals[stack.mask]).all()
