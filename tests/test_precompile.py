"""The install-time warm-up reaches every compiled path a run can take."""

from photostereo import synthetic
from photostereo.estimate import LAMBERTIAN_MODELS, MODELS, ROUGH_MODELS, check_estimate_options
from photostereo.integrate import METHODS, check_integrate_options
from photostereo.precompile import PATHS, warm_up_runs


def test_warm_up_covers_every_compiled_model_and_integrator():
    models = {model for model, _ in PATHS}
    integrators = {integrator for _, integrator in PATHS}
    # The official baseline has its compiled pass; robust Lambertian is NumPy only.
    assert set(MODELS) - set(LAMBERTIAN_MODELS) | {"lambertian"} <= models
    assert set(METHODS) <= integrators


def test_every_warm_up_run_is_one_reconstruct_accepts():
    # The warm-up asked lambertian+specular and the other non-rough models for roughness_mode
    # 'pixel', which reconstruct now refuses: make install's precompile step stopped there.
    stack = synthetic.render(synthetic.sphere((8, 8)), synthetic.ring_lights(6)).to_stack()
    runs = warm_up_runs()
    for model, integrator, options in runs:
        check_estimate_options(stack, model, options)
        check_integrate_options(integrator, {}, stack.shape)
    per_pixel = {model for model, _, options in runs if options.get("roughness_mode") == "pixel"}
    assert per_pixel == {model for model, _ in PATHS if model in ROUGH_MODELS}
