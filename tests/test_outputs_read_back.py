"""What a reconstruction folder holds, read back: report.json is strict JSON."""

import json

import numpy as np
import pytest

from photostereo import synthetic as sy


@pytest.fixture(scope="module")
def sphere_result():
    from photostereo.pipeline import reconstruct

    stack = sy.render(sy.sphere((24, 24)), sy.ring_lights(8, polar_deg=45.0)).to_stack()
    return reconstruct(stack, "lambertian-robust", shape_aware=None, make_mesh=False)


def strict_json(text: str):
    """Parse as RFC 8259 does: NaN and Infinity are not JSON (Python's json module accepts them)."""

    def refuse(constant):
        raise ValueError(f"not JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


def test_report_has_no_nan_or_infinity_from_numpy_values(sphere_result, tmp_path):
    from photostereo.output import write_outputs

    # NumPy scalars and short arrays reach the report from the estimators' info.
    sphere_result.estimate.info.update(probe_scalar=np.float64("nan"), probe_float32=np.float32("inf"),
                                       probe_array=np.array([1.5, np.nan, -np.inf]),
                                       probe_list=[np.float64("nan"), 2.0])
    try:
        write_outputs(tmp_path, sphere_result)
    finally:
        for key in ("probe_scalar", "probe_float32", "probe_array", "probe_list"):
            sphere_result.estimate.info.pop(key)
    report = strict_json((tmp_path / "report.json").read_text())
    estimation = report["estimation"]
    assert estimation["probe_scalar"] is None and estimation["probe_float32"] is None
    assert estimation["probe_array"] == [1.5, None, None]
    assert estimation["probe_list"] == [None, 2.0]


def test_write_json_writes_strict_json(tmp_path):
    from photostereo.io import write_json

    write_json(tmp_path / "a.json", {"residual": float("nan"), "range": np.array([0.0, np.inf]),
                                     "value": np.float32(2.5)})
    assert strict_json((tmp_path / "a.json").read_text()) == {"residual": None, "range": [0.0, None], "value": 2.5}


@pytest.mark.parametrize("camera", [None, "K"])
def test_the_height_figure_names_the_unit_of_the_height(tmp_path, monkeypatch, camera):
    """Orthographic heights are in pixels; with K the height is camera-frame z in the mean depth's units."""
    import photostereo.figures
    from photostereo.output import write_outputs
    from photostereo.pipeline import reconstruct

    labels = {}
    drawn = photostereo.figures.plot_maps

    def spy(maps, path, label, *args, **kwargs):
        labels[path.name] = label
        return drawn(maps, path, label, *args, **kwargs)

    monkeypatch.setattr(photostereo.figures, "plot_maps", spy)
    stack = sy.render(sy.sphere((24, 24)), sy.ring_lights(8, polar_deg=45.0)).to_stack()
    options = {} if camera is None else {"K": np.array([[500.0, 0, 11.5], [0, 500.0, 11.5], [0, 0, 1]]),
                                         "mean_depth": 80.0}
    result = reconstruct(stack, "lambertian-robust", shape_aware=None, make_mesh=False, integrate_options=options)
    write_outputs(tmp_path, result)
    if camera is None:
        assert labels["height.png"] == "height (px, +z toward the camera)"
    else:
        assert float(np.nanmax(result.height)) < -70.0
        assert "px" not in labels["height.png"] and "camera-frame z" in labels["height.png"]
        assert "mean depth 80" in labels["height.png"]


@pytest.mark.parametrize("camera", [None, "K"])
def test_the_report_frame_says_what_the_heights_are(tmp_path, camera):
    """report.json's frame says heights in pixels; with K they are camera-frame z in the mean depth's units."""
    from photostereo.conventions import FRAME
    from photostereo.output import write_outputs
    from photostereo.pipeline import reconstruct

    stack = sy.render(sy.sphere((24, 24)), sy.ring_lights(8, polar_deg=45.0)).to_stack()
    options = {} if camera is None else {"K": np.array([[500.0, 0, 11.5], [0, 500.0, 11.5], [0, 0, 1]])}
    write_outputs(tmp_path, reconstruct(stack, "lambertian-robust", shape_aware=None, make_mesh=False,
                                        integrate_options=options))
    frame = strict_json((tmp_path / "report.json").read_text())["frame"]
    if camera is None:
        assert frame == FRAME
    else:
        assert frame.startswith(FRAME) and "integration.extras.mean_depth" in frame and "z < 0" in frame


@pytest.mark.parametrize("target", ["stack", "parent"])
def test_save_never_replaces_the_stack_it_was_made_from(tmp_path, target):
    """``photostereo reconstruct --force`` refuses an OUTDIR that is or holds its inputs; ``photostereo.save``
    with ``force=True`` replaced the stack folder, images and all."""
    import photostereo as ps
    from photostereo.errors import PhotostereoError

    sy.write_scene(sy.render(sy.sphere((24, 24)), sy.ring_lights(8, polar_deg=45.0)), tmp_path / "stack")
    result = ps.reconstruct(ps.load_stack(tmp_path / "stack"), "lambertian-robust", shape_aware=None,
                            make_mesh=False)
    before = sorted(p.name for p in (tmp_path / "stack").iterdir())
    outdir = tmp_path / "stack" if target == "stack" else tmp_path
    with pytest.raises(PhotostereoError, match="which this run reads"):
        ps.save(result, outdir, force=True)
    assert sorted(p.name for p in (tmp_path / "stack").iterdir()) == before
    assert "001.png" in before


@pytest.mark.parametrize("model, options, expected", [
    # the CLI's options for a model that fits no roughness: it took neither, nor an iteration limit
    ("lambertian-robust", {"roughness_mode": "scene", "max_iter": None},
     {"roughness_mode": None, "roughness_evidence": None, "max_iter": None}),
    # the defaults a rough model ran with: one roughness, judged, at most 50 iterations
    ("oren-nayar", {}, {"roughness_mode": "scene", "roughness_evidence": True, "max_iter": 50}),
    ("fujii", {"roughness_mode": "pixel", "max_iter": 7},
     {"roughness_mode": "pixel", "roughness_evidence": None, "max_iter": 7}),
    # auto chooses its own mode and judges by its own rules
    ("auto", {"roughness_mode": "scene"}, {"roughness_mode": None, "roughness_evidence": None, "max_iter": 50}),
    ("lambertian-robust", {"loss": "cauchy"}, {"roughness_mode": None, "roughness_evidence": None, "max_iter": 50}),
])
def test_report_parameters_say_what_the_estimation_took(model, options, expected, tmp_path):
    """report.json's parameters recorded ``roughness_mode: "scene"`` for models that fit no roughness
    and for auto (which chooses its own), left out the default ``roughness_evidence`` (True) the
    rough models ran with, and gave ``max_iter: null`` for the default limit of 50."""
    from photostereo.output import write_outputs
    from photostereo.pipeline import reconstruct

    stack = sy.render(sy.sphere((16, 16)), sy.ring_lights(8, polar_deg=45.0), model="oren-nayar",
                      roughness=0.3).to_stack()
    result = reconstruct(stack, model, estimate_options=options, make_mesh=False, shape_aware=None)
    write_outputs(tmp_path, result)
    parameters = json.loads((tmp_path / "report.json").read_text())["parameters"]
    assert {name: parameters[name] for name in expected} == expected
