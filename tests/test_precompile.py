"""The install-time warm-up reaches every compiled path a run can take."""

from photostereo.estimate import LAMBERTIAN_MODELS, MODELS
from photostereo.integrate import METHODS
from photostereo.precompile import PATHS


def test_warm_up_covers_every_compiled_model_and_integrator():
    models = {model for model, _ in PATHS}
    integrators = {integrator for _, integrator in PATHS}
    # The official baseline has its compiled pass; robust Lambertian is NumPy only.
    assert set(MODELS) - set(LAMBERTIAN_MODELS) | {"lambertian"} <= models
    assert set(METHODS) <= integrators
