"""Per-light intensity scales fitted from the object (photostereo.estimate.intensities)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares

from photostereo import synthetic
from photostereo.errors import PhotostereoError, PhotostereoWarning
from photostereo.estimate import masked_observations, refine_intensities, scale_identifiability
from photostereo.stack import ImageStack

TRUE = np.array([1.0, 1.1, 1.3, 0.95, 1.0, 0.8, 1.05, 0.9])


def _told_unit(scene) -> ImageStack:
    """The scene's images with every intensity told as 1 (the truth is ``TRUE``)."""
    return ImageStack.from_arrays(scene.raw_images, scene.light_directions, scene.mask)


def _render(model="lambertian", roughness=0.0, noise=0.0):
    scene = synthetic.render(synthetic.sphere((40, 40)), synthetic.ring_lights(8, 40.0), model=model,
                             roughness=roughness, intensities=TRUE[:, None], noise=noise, seed=3)
    return _told_unit(scene)


def _small_problem(seed=0):
    """A sphere cap under 6 lights near the view, every observation clearly lit, with noise."""
    rng = np.random.default_rng(seed)
    normals = synthetic.sphere((14, 14)).normals.reshape(-1, 3)
    normals = normals[np.isfinite(normals[:, 0]) & (normals[:, 2] > 0.75)]
    lights = np.concatenate([synthetic.ring_lights(5, 25.0), [[0.0, 0.0, 1.0]]])
    scales = np.array([1.0, 1.2, 0.9, 1.1, 0.85, 1.05])
    albedo = rng.uniform(0.4, 0.8, len(normals))
    values = scales[:, None] * albedo[None] * (lights @ normals.T) + rng.normal(0, 0.005, (6, len(normals)))
    return values, np.ones(values.shape, bool), lights, scales


def test_agrees_with_least_squares_on_every_unknown():
    values, usable, lights, _ = _small_problem()
    k, p = values.shape
    ours = refine_intensities(values, usable, lights, reference=0, loss="l2", min_identifiability=0.0,
                              tolerance=1e-10, max_iter=500)
    start = np.concatenate([np.zeros(k - 1), (np.linalg.pinv(lights) @ values).T.ravel()])

    def residual(x):
        s = np.concatenate([[1.0], np.exp(x[:k - 1])])
        b = x[k - 1:].reshape(p, 3)
        return (s[:, None] * (lights @ b.T) - values).ravel()

    slow = least_squares(residual, start, xtol=1e-14, ftol=1e-14, gtol=1e-14)
    assert ours.converged
    np.testing.assert_allclose(ours.scales[1:], np.exp(slow.x[:k - 1]), rtol=1e-6)
    b = slow.x[k - 1:].reshape(p, 3)
    np.testing.assert_allclose(ours.fit.albedo, np.linalg.norm(b, axis=1), rtol=1e-5)


def test_joint_fit_recovers_scale_errors_of_a_lambertian_render():
    result = refine_intensities(*masked_observations(_render()), _render().light_directions, reference=0,
                                min_identifiability=0.0)
    np.testing.assert_allclose(result.scales, TRUE / TRUE[0], rtol=2e-3)
    assert result.converged and result.fitted_combinations == len(TRUE) - 1


def test_joint_fit_recovers_scale_errors_of_an_oren_nayar_render():
    stack = _render("oren-nayar", roughness=0.4)
    result = refine_intensities(*masked_observations(stack), stack.light_directions, "oren-nayar", reference=0,
                                min_identifiability=0.0)
    np.testing.assert_allclose(result.scales, TRUE / TRUE[0], rtol=5e-3)
    lambertian = refine_intensities(*masked_observations(stack), stack.light_directions, reference=0,
                                    min_identifiability=0.0)
    # The wrong model's misfit goes into the scales: the rough model is needed on a rough render.
    assert np.abs(lambertian.scales / (TRUE / TRUE[0]) - 1).max() > 5 * np.abs(result.scales / TRUE - 1).max()


def test_default_holds_only_the_two_tilt_combinations():
    """The default's scales differ from the truth by a factor linear in the light's direction across the view."""
    stack = _render(noise=0.002)
    result = refine_intensities(*masked_observations(stack), stack.light_directions, reference=0)
    assert result.fitted_combinations == len(TRUE) - 3
    off = np.log(result.scales / TRUE)
    design = np.column_stack([np.ones(len(TRUE)), stack.light_directions[:, :2]])  # the ring: l_z is constant
    coefficients = np.linalg.lstsq(design, off, rcond=None)[0]
    assert np.abs(design @ coefficients - off).max() < 0.01
    assert np.abs(off).max() > 0.05  # held, not fitted


def test_shares_a_sphere_against_a_plane():
    lights = synthetic.ring_lights(8, 40.0)
    sphere = synthetic.sphere((32, 32)).normals.reshape(-1, 3)
    sphere = sphere[np.isfinite(sphere[:, 0])]
    plane = np.tile([0.0, 0.0, 1.0], (100, 1))
    shares = {}
    for name, normals in (("sphere", sphere), ("plane", plane)):
        values = lights @ normals.T
        shares[name] = scale_identifiability(values, values > 0.2, lights, np.ones(8))
    assert shares["sphere"].shape == shares["plane"].shape == (7,)
    assert 0.02 < shares["sphere"][0] < 0.1 and shares["sphere"][2] > 0.5
    assert shares["plane"][1] < 1e-9 and shares["plane"][2] > 0.99


def test_a_plane_keeps_its_tilt_combinations_whatever_asked():
    rng = np.random.default_rng(1)
    lights = synthetic.ring_lights(8, 40.0)
    albedo = rng.uniform(0.3, 0.9, 300)
    values = TRUE[:, None] * albedo[None] * lights[:, 2:3]
    result = refine_intensities(values, np.ones(values.shape, bool), lights, reference=0, min_identifiability=0.0)
    assert result.fitted_combinations == len(TRUE) - 3
    assert np.all(np.isfinite(result.scales)) and result.scales[0] == 1.0


def test_warns_when_nothing_is_identifiable():
    stack = _render()
    with pytest.warns(PhotostereoWarning, match="no combination"):
        result = refine_intensities(*masked_observations(stack), stack.light_directions, min_identifiability=0.999)
    assert result.fitted_combinations == 0 and np.all(result.scales == 1.0)


def test_cardinality_and_reference():
    stack = _render()
    intensities, usable = masked_observations(stack)
    result = refine_intensities(intensities, usable, stack.light_directions)
    k, p = intensities.shape
    assert result.scales.shape == (k,) and result.lit_pixels.shape == (k,)
    assert result.information_shares.shape == (k - 1,)
    assert result.fit.normals.shape == (p, 3) and result.fit.albedo.shape == (p,)
    assert result.scales[result.reference] == 1.0
    medians = [np.median(v[u]) for v, u in zip(intensities, usable)]
    assert result.reference == int(np.argmax(medians))
    four = refine_intensities(intensities[:4], usable[:4], stack.light_directions[:4], reference=3)
    assert four.scales.shape == (4,) and four.scales[3] == 1.0
    report = result.as_dict()
    assert len(report["scales"]) == k and report["reference"] == result.reference


@pytest.mark.parametrize("change, message", [
    (lambda a: {**a, "intensities": a["intensities"][:3], "usable": a["usable"][:3], "lights": a["lights"][:3]},
     "lights: refining intensities needs at least 4 lights, got 3"),
    (lambda a: {**a, "usable": a["usable"][:, :5]}, "usable"),
    (lambda a: {**a, "lights": a["lights"][:, :2]}, "lights"),
    (lambda a: {**a, "model": "phong"}, "model"),
    (lambda a: {**a, "loss": "tukey"}, "loss"),
    (lambda a: {**a, "min_shading": 1.5}, "min_shading"),
    (lambda a: {**a, "reference": 8}, "reference: a light index below 8"),
    (lambda a: {**a, "min_identifiability": -0.1}, "min_identifiability"),
    (lambda a: {**a, "usable": np.concatenate([a["usable"][:7], np.zeros_like(a["usable"][:1])])},
     "lights: light 7 clearly lights only 0 usable pixels"),
])
def test_bad_input_names_the_parameter(change, message):
    stack = _render()
    intensities, usable = masked_observations(stack)
    arguments = {"intensities": intensities, "usable": usable, "lights": stack.light_directions}
    with pytest.raises(PhotostereoError, match=message):
        refine_intensities(**change(arguments))


def _scene_folder(tmp_path):
    """A Lambertian render under ``TRUE`` whose intensities file says all 1."""
    folder = tmp_path / "stack"
    scene = synthetic.render(synthetic.sphere((40, 40)), synthetic.ring_lights(8, 40.0), intensities=TRUE[:, None])
    synthetic.write_scene(scene, folder)
    (folder / "light_intensities.txt").write_text("1 1 1\n" * len(TRUE))
    return folder


def test_cli_records_the_scales_and_that_they_were_applied(tmp_path, capsys):
    import json

    from photostereo.cli.main import main

    folder = _scene_folder(tmp_path)
    reports = {}
    for flag in ([], ["--refine-intensities"]):
        out = tmp_path / f"out{len(flag)}"
        assert main(["reconstruct", str(folder), "-o", str(out), "--model", "lambertian-robust", "--quiet",
                     *flag]) == 0
        reports[len(flag)] = json.loads((out / "report.json").read_text())
    refined = reports[1]
    assert refined["parameters"]["refine_intensities"] is True and reports[0]["parameters"]["refine_intensities"] is False
    record = refined["estimation"]["intensity_refinement"]
    assert record["applied"] is True and len(record["scales"]) == len(TRUE)
    assert record["scales"][record["reference"]] == 1.0 and record["fitted_combinations"] == len(TRUE) - 3
    assert "intensity_refinement" not in reports[0]["estimation"]
    # The two tilt combinations held, most of TRUE's error stays (5.98 deg, refined 5.57).
    assert refined["errors_deg"]["mean"] < 0.95 * reports[0]["errors_deg"]["mean"]


def test_refinement_needs_the_whole_stack_in_memory(tmp_path, capsys):
    from photostereo.cli.main import main
    from photostereo.pipeline import reconstruct

    folder = _scene_folder(tmp_path)
    out = tmp_path / "out"
    assert main(["reconstruct", str(folder), "-o", str(out), "--tile-rows", "8", "--refine-intensities",
                 "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--refine-intensities" in err and not out.exists()
    with pytest.raises(PhotostereoError, match="refine_intensities: needs the whole stack"):
        reconstruct(_render(), "lambertian-robust", refine_intensities=True, estimator=lambda s, m, **o: None)
    with pytest.raises(PhotostereoError, match="refine_intensities: expected True or False"):
        reconstruct(_render(), "lambertian-robust", refine_intensities="yes")


def test_scales_nothing_identifies_are_not_applied(monkeypatch):
    from photostereo.estimate import intensities
    from photostereo.pipeline import refined_stack

    stack = _render()
    monkeypatch.setattr(intensities, "MIN_IDENTIFIABILITY", 0.999)
    with pytest.warns(PhotostereoWarning, match="no combination"):
        same, record = refined_stack(stack, "lambertian-robust")
    assert same is stack and record["applied"] is False and record["fitted_combinations"] == 0
    monkeypatch.undo()
    refined, record = refined_stack(stack, "lambertian-robust")
    assert record["applied"] is True
    np.testing.assert_allclose(refined.light_intensities[:, 0], record["scales"])
    np.testing.assert_allclose(refined.images * np.array(record["scales"])[:, None, None, None], stack.images,
                               rtol=1e-5, atol=1e-7)
