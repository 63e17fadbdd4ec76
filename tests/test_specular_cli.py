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


def test_compare_refuses_the_specular_models_in_one_line(tmp_path, capsys):
    stack = _shiny_folder(tmp_path / "stack", sy.cone_lights(8, 50.0, seed=3))
    code = main(["compare", str(stack), "-o", str(tmp_path / "out"), "--models", "lambertian,fujii+specular"])
    assert code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        "photostereo: error: --models: compare does not yet predict the diffuse + specular model 'fujii+specular'; "
        "run it with reconstruct")
    assert not (tmp_path / "out").exists()
