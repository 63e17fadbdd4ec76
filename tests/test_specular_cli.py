"""The diffuse + specular models on the command line: the specular map, and one-line errors."""

import json

import numpy as np

from photostereo import synthetic as sy
from photostereo.cli.main import main
from photostereo.estimate.specular import LOBE_ALPHAS


def _shiny_folder(folder, lights):
    scene = sy.render(sy.sphere((32, 32)), lights, albedo=0.5, specular=0.4, shininess=60.0)
    sy.write_scene(scene, folder)
    return folder


def test_reconstruct_writes_the_specular_map(tmp_path):
    stack = _shiny_folder(tmp_path / "stack", sy.cone_lights(24, 50.0, seed=3))
    out = tmp_path / "out"
    assert main(["reconstruct", str(stack), "-o", str(out), "--model", "lambertian+specular", "--quiet"]) == 0
    lobes = np.load(out / "specular.npy")
    assert lobes.shape == (32, 32, 2) and lobes.dtype == np.float32
    inside = np.isfinite(np.load(out / "normals.npy")[..., 0])
    assert np.nanmax(lobes[inside]) > 0.0 and np.all(lobes[inside] >= 0.0)
    report = json.loads((out / "report.json").read_text())
    assert report["model"] == "lambertian+specular"
    assert report["estimation"]["specular"]["lobe_alphas"] == list(LOBE_ALPHAS)
    assert "specular.npy" in report["outputs"]


def test_too_few_lights_is_one_line_and_writes_nothing(tmp_path, capsys):
    stack = _shiny_folder(tmp_path / "stack", sy.ring_lights(4, 40.0))
    out = tmp_path / "out"
    assert main(["reconstruct", str(stack), "-o", str(out), "--model", "fujii+specular"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "photostereo: error: lights: fujii+specular needs at least 5 lights (normal, albedo and " \
                      "2 lobe weights), got 4"
    assert not any(line.startswith("Traceback") for line in err)
    assert not out.exists()


def test_unknown_model_name_exits_2(tmp_path, capsys):
    stack = _shiny_folder(tmp_path / "stack", sy.cone_lights(8, 50.0, seed=3))
    try:
        code = main(["reconstruct", str(stack), "-o", str(tmp_path / "out"), "--model", "phong+specular"])
    except SystemExit as stop:  # argparse's choices
        code = stop.code
    assert code == 2
    assert "phong+specular" in capsys.readouterr().err


def test_compare_predicts_the_lobes_of_the_specular_models(tmp_path):
    """The diffuse + specular fit's prediction has its lobes: on a shiny sphere its RMS
    residual is below robust Lambertian's, and so is its median error on the held-out
    light (its RMS there is not: a narrow lobe fitted to the tails of a highlight
    overshoots its peak under a light it did not see, 8.4 against 0.85 at worst)."""
    from photostereo.comparison import compare_models

    stack = sy.render(sy.sphere((32, 32)), sy.cone_lights(24, 50.0, seed=3), albedo=0.5, specular=0.4,
                      shininess=60.0, noise=0.002).to_stack()
    comparison = compare_models(stack, ["lambertian-robust", "lambertian+specular"], budgets=())
    robust, shiny = comparison.runs
    assert shiny.rms_residual < 0.7 * robust.rms_residual
    held_out = comparison.held_out
    median = {m: np.nanmedian(np.abs(render - held_out.real)) for m, render in held_out.renders.items()}
    assert median["lambertian+specular"] < 0.6 * median["lambertian-robust"]


def test_compare_takes_the_specular_models_on_the_command_line(tmp_path):
    stack = _shiny_folder(tmp_path / "stack", sy.cone_lights(8, 50.0, seed=3))
    assert main(["compare", str(stack), "-o", str(tmp_path / "out"), "--models", "lambertian,fujii+specular",
                 "--quiet"]) == 0
    assert (tmp_path / "out").is_dir()
