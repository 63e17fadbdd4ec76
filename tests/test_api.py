"""The Python API as a notebook uses it: argument checks, reprs, one default, save, from_arrays."""

from __future__ import annotations

import contextlib
import dataclasses
import doctest
import importlib
import inspect
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import photostereo as ps
from photostereo import synthetic as sy
from photostereo.cli.main import build_parser, main
from photostereo.errors import PhotostereoError
from photostereo.io import build_stack, load_stack, raw_flags

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scene():
    return sy.render(sy.sphere((24, 24)), sy.grid_lights(4, 3), albedo=0.7, noise=0.002)


@pytest.fixture(scope="module")
def stack(scene):
    return scene.to_stack()


@pytest.fixture(scope="module")
def estimate(stack):
    return ps.estimate_normals(stack, "lambertian-robust")


def rejected(call, name: str) -> str:
    """Run ``call``; it must raise a one-line PhotostereoError that starts with ``name:``."""
    with pytest.raises(PhotostereoError) as info:
        call()
    message = str(info.value)
    assert message.startswith(f"{name}: ") and "\n" not in message, message
    return message


# ------------------------------------------------------------------ argument checks


def test_wrong_types_and_shapes_are_named_errors(stack, estimate, scene, tmp_path):
    raw = list(scene.raw_images)
    cases = [
        ("regions", lambda: ps.estimate_normals(stack, regions=(3, 3))),
        ("tile_pixels", lambda: ps.estimate_normals(stack, "lambertian-robust", tile_pixels=1.5)),
        ("stack", lambda: ps.estimate_normals(stack.images, "lambertian-robust")),
        ("k", lambda: ps.integrate(estimate.normals, estimate.valid, method="dct", k=2)),
        ("rtol", lambda: ps.integrate(estimate.normals, estimate.valid, rtol="tight")),
        ("mesh", lambda: ps.export_mesh(None, tmp_path / "m.ply")),
        ("mask", lambda: build_stack(raw, scene.light_directions, mask=scene.mask.astype(np.uint8) * 255)),
        ("path", lambda: ps.load_stack(None)),
        ("integrator", lambda: ps.reconstruct(stack, "lambertian", ["lsq"])),
        ("estimate_options", lambda: ps.reconstruct(stack, "lambertian", estimate_options="fast")),
        ("albedo", lambda: ps.radiance("oren-nayar", [[0, 0, 1.0]], [[0, 0, 1.0]], "grey", 0.2)),
    ]
    for name, call in cases:
        rejected(call, name)


def test_every_public_function_checks_its_first_argument():
    """Every function of the curated API, given None for each required argument."""
    functions = [getattr(ps, n) for n in ps.__all__ if inspect.isfunction(getattr(ps, n))]
    functions.append(importlib.import_module("photostereo.integrate").integrate)  # ps.integrate: the module
    assert len(functions) >= 10
    for function in functions:
        required = [p.name for p in inspect.signature(function).parameters.values()
                    if p.default is p.empty and p.kind is p.POSITIONAL_OR_KEYWORD]
        with pytest.raises(PhotostereoError, match=rf"^{required[0]}: "):
            function(*[None] * len(required))


@pytest.mark.parametrize("change, words", [
    (lambda s: {"light_directions": s.light_directions * [1, 1, -1]}, "below the horizon"),
    (lambda s: {"light_directions": s.light_directions * 10}, "not unit length (light 1 has length 10)"),
    (lambda s: {"images": np.where(s.dark, np.nan, 0.0)[..., None].astype(np.float32)}, "NaN"),
])
def test_image_stack_refuses_lights_and_images_that_lie(stack, change, words):
    fields = {f.name: getattr(stack, f.name) for f in dataclasses.fields(stack)}
    message = rejected(lambda: ps.ImageStack(**{**fields, **change(stack)}), next(iter(change(stack))))
    assert words in message


@pytest.mark.parametrize("model, options, name, words", [
    ("lambertian", {"roughness_mode": "pixel"}, "roughness_mode", "model='lambertian' fits none"),
    ("lambertian-robust", {"roughness_mode": "region", "regions": np.zeros((24, 24), int)}, "roughness_mode",
     "model='lambertian-robust' fits none"),
    ("auto", {"roughness_mode": "pixel"}, "roughness_mode", "auto chooses its own"),
    ("fujii+specular", {"roughness_mode": "pixel"}, "roughness_mode",
     "model='fujii+specular' always fits one for the scene"),
    ("lambertian-robust", {"roughness_evidence": False}, "roughness_evidence", "model='lambertian-robust' fits none"),
    ("lambertian+specular", {"roughness_evidence": False}, "roughness_evidence",
     "model='lambertian+specular' fits none"),
    ("auto", {"roughness_evidence": False}, "roughness_evidence", "auto decides by the same rules"),
    ("oren-nayar", {"roughness_mode": "pixel", "roughness_evidence": False}, "roughness_evidence",
     "roughness_mode='pixel' fits one per pixel"),
])
def test_roughness_options_the_model_would_ignore_are_refused(stack, model, options, name, words):
    """They were dropped without a word: estimate_normals(stack, "lambertian", roughness_mode="pixel")
    returned the plain Lambertian estimate, as the CLI's --roughness-mode refuses to."""
    assert words in rejected(lambda: ps.estimate_normals(stack, model, **options), name)


def test_roughness_defaults_given_explicitly_are_taken(stack):
    """The defaults, spelled out, change nothing (the CLI passes roughness_mode="scene" to every model)."""
    plain = ps.estimate_normals(stack, "lambertian-robust")
    spelled = ps.estimate_normals(stack, "lambertian-robust", roughness_mode="scene", roughness_evidence=True)
    assert np.array_equal(plain.normals, spelled.normals, equal_nan=True)
    rough = ps.estimate_normals(stack, "oren-nayar", roughness_mode="pixel", roughness_evidence=True)
    assert rough.roughness[stack.mask].std() > 0  # one per pixel

@pytest.mark.parametrize("model", ["lambertian", "lambertian-robust", "lambertian+specular"])
def test_an_iteration_limit_the_model_would_ignore_is_refused(stack, model):
    """max_iter=5 for a model that does not iterate returned its estimate as without it, where
    the CLI refuses --max-iter."""
    message = rejected(lambda: ps.estimate_normals(stack, model, max_iter=5), "max_iter")
    assert f"model={model!r} takes no iteration limit" in message


def test_an_iteration_limit_the_model_uses_is_taken(stack):
    """A robust loss iterates: there max_iter is the IRLS limit (and None, the default, is taken anywhere)."""
    rough = sy.render(sy.sphere((24, 24)), sy.grid_lights(4, 3), model="oren-nayar", roughness=0.5).to_stack()
    free = ps.estimate_normals(rough, "lambertian-robust", loss="cauchy")  # the misfit is reweighted
    limited = ps.estimate_normals(rough, "lambertian-robust", loss="cauchy", max_iter=1)
    assert free.iterations[free.valid].max() > 1 and limited.iterations[limited.valid].max() == 1
    assert np.array_equal(ps.estimate_normals(stack, "lambertian", max_iter=None).normals,
                          ps.estimate_normals(stack, "lambertian").normals, equal_nan=True)

class _Stages:
    """A progress reporter that records the stages entered."""

    def __init__(self):
        self.entered = []

    def stage(self, name, what):
        self.entered.append(name)
        return contextlib.nullcontext()


@pytest.mark.parametrize("model, options, name", [
    ("lambertian-robust", {"loss": "huber"}, "loss"),
    ("lambertian", {"loss": "cauchy"}, "loss"),
    ("oren-nayar", {"max_iter": 0}, "max_iter"),
    ("lambertian-robust", {"roughness_mode": "pixel"}, "roughness_mode"),
    ("lambertian-robust", {"trim": (0.6, 0.5)}, "trim"),
])
def test_reconstruct_checks_the_estimate_options_before_any_work(stack, model, options, name):
    """With refine_intensities=True a bad estimate option (loss="huber") was named only after
    the per-light intensities had been fitted (the refinement, then estimate_normals' check)."""
    stages = _Stages()
    rejected(lambda: ps.reconstruct(stack, model, refine_intensities=True, estimate_options=options,
                                    progress=stages), name)
    assert stages.entered == []


@pytest.mark.parametrize("integrator, options, name", [
    ("lsq", {"k": 2.0}, "k"),
    ("lsq", {"mean_depth": 50.0}, "mean_depth"),  # the CLI: --mean-depth needs --K
    ("dct", {"K": np.array([[30.0, 0, 12], [0, 30.0, 12], [0, 0, 1]])}, "method"),
    ("bilateral", {"k": "sharp"}, "k"),
    ("lsq", {"K": np.eye(2)}, "K"),
    ("lsq", {"K": np.array([[30.0, 0, 12], [0, 30.0, 12], [0, 0, 1]]), "mean_depth": -1.0}, "mean_depth"),
])
def test_reconstruct_checks_the_integrate_options_before_any_work(stack, integrator, options, name):
    """An integrate option the integrator does not take (k for lsq, mean_depth without K, K for
    dct) was named only once the normals had been estimated, and the shape-aware decision made."""
    stages = _Stages()
    rejected(lambda: ps.reconstruct(stack, "lambertian-robust", integrator, integrate_options=options,
                                    progress=stages), name)
    assert stages.entered == []

# ------------------------------------------------------------------ integrate stays a function


def test_integrate_stays_callable_whatever_is_imported():
    # A fresh interpreter: in this one the submodule may already be imported.
    script = """
import importlib, types
import numpy as np
import photostereo as ps
from photostereo import synthetic as sy
stack = sy.render(sy.sphere((16, 16)), sy.grid_lights(4, 3)).to_stack()
n, m = stack.normals_gt, stack.mask
heights = [ps.integrate(n, m)[0], ps.integrate(n, m)[0]]
ps.reconstruct(stack, "lambertian", make_mesh=False)
heights.append(ps.integrate(n, m)[0])
import photostereo.integrate as module
heights.append(ps.integrate(n, m)[0])
heights.append(module(n, m)[0])
assert module.integrate_lsq(n, m)[0].shape == n.shape[:2]  # the submodule reads as a module too
from photostereo import integrate
heights.append(integrate(n, m, method="lsq")[0])
assert all(np.array_equal(h, heights[0], equal_nan=True) for h in heights)
print("ok", len(heights))
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.split() == ["ok", "6"], done.stderr[-2000:]


# ------------------------------------------------------------------ reprs


def test_reprs_are_short_and_give_the_key_figures(stack):
    result = ps.reconstruct(stack, "oren-nayar", make_mesh=True)
    est = result.estimate
    texts = {
        "stack": (repr(stack), [f"{stack.num_lights} lights", f"{int(stack.mask.sum())} mask pixels", "16-bit",
                                f"{stack.images.shape}"]),
        "estimate": (repr(est), ["'oren-nayar'", f"{int(est.valid.sum())} of {int(stack.mask.sum())} pixels valid",
                                 f"roughness mean {np.nanmean(est.roughness[est.valid]):.3g} sigma_rad",
                                 f"iterations mean {est.iterations[est.valid].mean():.3g}"]),
        "integration": (repr(result.integration), [f"{result.integration.iterations} iterations", "'lsq'"]),
        "reconstruction": (repr(result), [f"{len(result.mesh.faces)} faces", f"{result.integration.iterations} iterations",
                                          f"mean {result.error_stats['mean']:.3g} deg"]),
    }
    for what, (text, figures) in texts.items():
        assert len(text.splitlines()) <= 4 and len(text) < 500, (what, text)
        for figure in figures:
            assert figure in text, (what, figure, text)


# ------------------------------------------------------------------ one default, save, from_arrays


def test_the_api_default_model_is_the_clis(stack):
    cli_default = build_parser().parse_args(["reconstruct", "s", "-o", "o"]).model
    assert cli_default == "auto"
    for function in (ps.estimate_normals, ps.reconstruct):
        assert inspect.signature(function).parameters["model"].default == cli_default
    # And it runs the selection: its evidence is in the estimate.
    assert "selection" in ps.reconstruct(stack, make_mesh=False).estimate.info


def test_save_writes_what_the_cli_writes(scene, tmp_path, capsys):
    folder = sy.write_scene(scene, tmp_path / "stack")
    assert main(["reconstruct", str(folder), "-o", str(tmp_path / "cli"), "--model", "lambertian-robust",
                 "--quiet"]) == 0
    result = ps.reconstruct(load_stack(folder), "lambertian-robust")
    assert ps.save(result, tmp_path / "api") == tmp_path / "api"
    cli, api = tmp_path / "cli", tmp_path / "api"
    assert sorted(p.name for p in api.iterdir()) == sorted(p.name for p in cli.iterdir())
    for name in ("normals.npy", "height.npy", "valid.npy", "albedo.npy"):
        assert np.array_equal(np.load(api / name), np.load(cli / name), equal_nan=True), name
    reports = [json.loads((d / "report.json").read_text()) for d in (api, cli)]
    for key in ("model", "integrator", "stack", "pixels", "errors_deg", "outputs"):
        assert reports[0][key] == reports[1][key], key
    # Through the same safe folder: a non-empty OUTDIR is kept unless force.
    rejected(lambda: ps.save(result, cli), str(cli))
    assert ps.save(result, cli, force=True, mesh_format="obj") == cli and (cli / "mesh.obj").is_file()
    assert not (cli / "mesh.ply").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["api", "cli", "stack"]


def test_from_arrays_flags_raw_values_as_the_readers_do(scene):
    raw = scene.raw_images[..., 0].copy()  # (K, H, W) uint16
    raw[0, 12, 12] = 65535
    intensities = np.linspace(0.5, 1.5, len(raw))
    stack = ps.ImageStack.from_arrays(raw, scene.light_directions, mask=scene.mask, intensities=intensities)
    saturated, dark = raw_flags(raw[..., None])
    assert np.array_equal(stack.saturated, saturated) and np.array_equal(stack.dark, dark)
    assert stack.saturated[0, 12, 12] and stack.dark.sum() == (raw <= 65535 / 255).sum()
    expected = raw / 65535.0 / intensities[:, None, None]
    assert np.allclose(stack.images[..., 0], expected, rtol=1e-6) and stack.bit_depth == 16
    rejected(lambda: ps.ImageStack.from_arrays(raw, scene.light_directions, mask=scene.mask.astype(np.uint8)), "mask")
    rejected(lambda: ps.ImageStack.from_arrays(raw[0], scene.light_directions), "images")


def test_load_stack_docstring_documents_and_its_example_runs(monkeypatch):
    doc = ps.load_stack.__doc__
    for section in ("Parameters", "Returns", "Raises", "Examples"):
        assert f"\n    {section}\n    {'-' * len(section)}\n" in doc, section
    for name in inspect.signature(ps.load_stack).parameters:
        assert f"\n    {name} : " in doc, name
    monkeypatch.chdir(REPO)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    for test in doctest.DocTestFinder().find(ps.load_stack, "load_stack", globs={}):
        runner.run(test)
    assert runner.summarize(verbose=False) == doctest.TestResults(failed=0, attempted=3)
