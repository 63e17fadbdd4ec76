"""Tests of the reflectance models: known values, independent angle-form references,
finite-difference derivatives, shadows and bad input."""

import numpy as np
import pytest

from photostereo.errors import PhotostereoError
from photostereo.reflectance import (
    FON_C1,
    FON_C2,
    LINEAR_IN_ALBEDO,
    MODELS,
    ROUGHNESS_BOUNDS,
    directional_albedo,
    fon_g,
    radiance,
    radiance_and_jacobian,
    retract,
    tangent_basis,
)

ROUGH = {"lambertian": 0.0, "oren-nayar": 0.5, "oren-nayar-full": 0.5, "fujii": 0.6, "eon": 0.6}


def random_unit(rng, count, min_z):
    v = rng.normal(size=(count, 3))
    v[:, 2] = np.abs(v[:, 2])
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    keep = v[:, 2] > min_z
    return v[keep]


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(1)
    normals = random_unit(rng, 400, 0.15)
    lights = random_unit(rng, 30, 0.2)
    albedo = rng.uniform(0.2, 0.95, len(normals))
    return normals, lights, albedo


# ------------------------------------------------------------------ known values


@pytest.mark.parametrize("model", MODELS)
def test_roughness_zero_is_exactly_lambert(model, scene):
    normals, lights, albedo = scene
    lights = np.vstack([lights, [[0.0, -1.0, 0.0]]])  # a light behind many normals
    got = radiance(model, normals, lights, albedo, 0.0)
    want = albedo * np.maximum(0.0, lights @ normals.T)
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("roughness", [0.3, 1.0])
@pytest.mark.parametrize("view_deg", [0.0, 30.0, 60.0, 80.0, 88.0])
def test_eon_white_furnace_is_one_at_every_view_angle(roughness, view_deg):
    assert directional_albedo("eon", 1.0, roughness, np.radians(view_deg)) == pytest.approx(1.0, abs=1e-5)


def test_qualitative_directional_albedo_at_sigma_one_along_the_normal():
    assert directional_albedo("oren-nayar", 1.0, 1.0, 0.0) == pytest.approx(0.624, abs=5e-4)


@pytest.mark.parametrize("model", ["oren-nayar", "oren-nayar-full", "fujii"])
def test_single_scattering_models_lose_energy_when_rough(model):
    rough = 0.8 if model == "fujii" else 0.8
    for view_deg in (0.0, 45.0):
        assert directional_albedo(model, 1.0, rough, np.radians(view_deg)) < 0.97
    assert directional_albedo(model, 1.0, 0.0, 0.3) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("view_deg", [0.0, 20.0, 50.0, 75.0, 85.0])
def test_fon_directional_albedo_matches_the_analytic_g(view_deg):
    """Numerical integration of the FON model against the paper's closed form E = A(1 + rG/pi)."""
    r = 0.7
    mu = np.cos(np.radians(view_deg))
    g, _ = fon_g(np.array([mu]))
    want = (1.0 + r * g[0] / np.pi) / (1.0 + FON_C1 * r)
    assert directional_albedo("fujii", 1.0, r, np.radians(view_deg)) == pytest.approx(want, abs=2e-6)


def test_fon_average_albedo_constant():
    """The hemispherical average 2 int E mu dmu is A (1 + C2 r), the constant EON relies on."""
    nodes, weights = np.polynomial.legendre.leggauss(400)
    mu = 0.5 * (nodes + 1.0)
    g, _ = fon_g(mu)
    average_g_over_pi = np.sum(0.5 * weights * 2.0 * mu * g) / np.pi
    assert average_g_over_pi == pytest.approx(FON_C2, abs=1e-8)


@pytest.mark.parametrize("rho", [0.3, 0.8])
def test_eon_albedo_matches_the_papers_closed_form(rho):
    """E_EON = rho E_FON + rho_ms (1 - E_FON), with E_FON integrated from the FON model."""
    r, view = 0.9, np.radians(40.0)
    e_fon = directional_albedo("fujii", 1.0, r, view)
    avg = (1.0 + FON_C2 * r) / (1.0 + FON_C1 * r)
    rho_ms = rho * rho * avg / (1.0 - rho * (1.0 - avg))
    want = rho * e_fon + rho_ms * (1.0 - e_fon)
    assert directional_albedo("eon", rho, r, view) == pytest.approx(want, abs=2e-6)


def test_fon_g_derivative_and_limits():
    mu = np.array([1e-3, 0.1, 0.5, 0.9, 0.999, 1.0 - 1e-9, 1.0])
    g, dg = fon_g(mu)
    h = 1e-7
    inner = mu[:-2]
    fd = (fon_g(inner + h)[0] - fon_g(inner - h)[0]) / (2 * h)
    np.testing.assert_allclose(dg[:-2], fd, rtol=1e-5, atol=1e-6)
    assert g[-1] == 0.0 and abs(dg[-1]) < 1e-12
    assert g[0] == pytest.approx(np.pi / 2 - 2.0 / 3.0, abs=3e-3)  # G(0) = pi/2 - 2/3


# ---------------------------------------------------- independent angle-form references


def angles(normal, light, view):
    """theta_i, theta_r, cos(phi_i - phi_r) in the normal's frame, the paper's way."""
    ci, cr = normal @ light, normal @ view
    th_i, th_r = np.arccos(np.clip(ci, -1, 1)), np.arccos(np.clip(cr, -1, 1))
    li = light - ci * normal
    vr = view - cr * normal
    cphi = li @ vr / (np.linalg.norm(li) * np.linalg.norm(vr))
    return ci, th_i, th_r, cphi


def qon_reference(normal, light, view, rho, sigma):
    ci, th_i, th_r, cphi = angles(normal, light, view)
    if ci <= 0:
        return 0.0
    a = 1 - 0.5 * sigma**2 / (sigma**2 + 0.33)
    b = 0.45 * sigma**2 / (sigma**2 + 0.09)
    alpha, beta = max(th_i, th_r), min(th_i, th_r)
    return rho * ci * (a + b * max(0.0, cphi) * np.sin(alpha) * np.tan(beta))


def full_reference(normal, light, view, rho, sigma):
    ci, th_i, th_r, cphi = angles(normal, light, view)
    if ci <= 0:
        return 0.0
    s2 = sigma**2
    alpha, beta = max(th_i, th_r), min(th_i, th_r)
    c1 = 1 - 0.5 * s2 / (s2 + 0.33)
    c2 = 0.45 * s2 / (s2 + 0.09) * (np.sin(alpha) if cphi >= 0 else np.sin(alpha) - (2 * beta / np.pi) ** 3)
    c3 = 0.125 * s2 / (s2 + 0.09) * (4 * alpha * beta / np.pi**2) ** 2
    l1 = ci * (c1 + cphi * c2 * np.tan(beta) + (1 - abs(cphi)) * c3 * np.tan((alpha + beta) / 2))
    l2 = 0.17 * rho * ci * s2 / (s2 + 0.13) * (1 - cphi * (2 * beta / np.pi) ** 2)
    return rho * (l1 + l2)


@pytest.mark.parametrize(
    "model, reference", [("oren-nayar", qon_reference), ("oren-nayar-full", full_reference)]
)
def test_vector_form_matches_the_angle_form(model, reference, scene):
    normals, lights, albedo = scene
    normals, albedo = normals[:60], albedo[:60]
    view = np.array([0.0, 0.0, 1.0])
    for sigma in (0.2, 0.7, 1.2):
        got = radiance(model, normals, lights, albedo, sigma)
        want = np.array(
            [[reference(n, l, view, a, sigma) for n, a in zip(normals, albedo)] for l in lights]
        )
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-13)


def test_eon_matches_the_papers_form(scene):
    """EON as the paper writes it (eps-clamped lobe, rho_ms), against the cancellation-free form."""
    normals, lights, albedo = scene
    r = 0.8
    ci = lights @ normals.T
    cr = normals[:, 2][None]
    s = lights[:, 2][:, None] - ci * cr
    q = np.where(s > 0, s / np.maximum(ci, cr), s)
    af = 1 / (1 + FON_C1 * r)
    g_i = fon_g(np.clip(ci, 1e-4, 1))[0]
    g_o = fon_g(cr)[0]
    e_i, e_o = af * (1 + r * g_i / np.pi), af * (1 + r * g_o / np.pi)
    avg = af * (1 + FON_C2 * r)
    rho_ms = albedo**2 * avg / (1 - albedo * (1 - avg))
    f = albedo * af * (1 + r * q) + rho_ms * (1 - e_o) * (1 - e_i) / (1 - avg)
    want = np.where(ci > 0, f * ci, 0.0)
    np.testing.assert_allclose(radiance("eon", normals, lights, albedo, r), want, rtol=1e-10, atol=1e-12)


def test_fujii_is_the_eon_single_scattering_lobe_and_blender_coefficients(scene):
    normals, lights, albedo = scene
    r = 0.5
    ci = lights @ normals.T
    cr = normals[:, 2][None]
    s = lights[:, 2][:, None] - ci * cr
    t = np.where(s > 0, np.maximum(ci, cr), 1.0)
    a = 1 / (np.pi + (np.pi / 2 - 2 / 3) * r)  # Fujii / Cycles A, B = r A
    want = np.pi * albedo * np.maximum(ci, 0) * (a + r * a * s / t)
    np.testing.assert_allclose(radiance("fujii", normals, lights, albedo, r), want, rtol=1e-12, atol=1e-14)


# ------------------------------------------------------------------ derivatives


def away_from_kinks(normals, lights, view=np.array([0.0, 0.0, 1.0])):
    ci = lights @ normals.T
    cr = (normals @ view)[None]
    s = (lights @ view)[:, None] - ci * cr
    return (np.abs(s) > 1e-3) & (np.abs(ci - cr) > 1e-3) & (np.abs(ci) > 1e-3)


@pytest.mark.parametrize("model", MODELS)
def test_jacobian_matches_finite_differences(model, scene):
    normals, lights, albedo = scene
    normals = np.vstack([normals, [[0.0, 0.0, 1.0]]])  # the view axis, where tan(beta) = 0
    albedo = np.append(albedo, 0.6)
    rough = np.full(len(normals), ROUGH[model])
    shading = radiance_and_jacobian(model, normals, lights, albedo, rough)
    ok = away_from_kinks(normals, lights)
    h = 1e-6
    for j in range(2):
        step = np.zeros((len(normals), 2))
        step[:, j] = h
        fd = (radiance(model, retract(normals, step), lights, albedo, rough)
              - radiance(model, retract(normals, -step), lights, albedo, rough)) / (2 * h)
        np.testing.assert_allclose(shading.d_normal[..., j][ok], fd[ok], rtol=1e-6, atol=1e-8)
    fd_a = (radiance(model, normals, lights, albedo + h, rough)
            - radiance(model, normals, lights, albedo - h, rough)) / (2 * h)
    np.testing.assert_allclose(shading.d_albedo, fd_a, rtol=1e-6, atol=1e-8)
    if model != "lambertian":
        fd_r = (radiance(model, normals, lights, albedo, rough + h)
                - radiance(model, normals, lights, albedo, rough - h)) / (2 * h)
        np.testing.assert_allclose(shading.d_roughness, fd_r, rtol=1e-6, atol=1e-8)
        assert np.abs(shading.d_roughness).max() > 1e-2  # the derivative is not trivially 0


@pytest.mark.parametrize("model", ["oren-nayar", "fujii", "eon", "oren-nayar-full"])
def test_jacobian_at_small_roughness_and_tilted_view(model, scene):
    normals, lights, albedo = scene
    view = np.array([0.3, -0.2, 1.0])
    view /= np.linalg.norm(view)
    rough = 0.02
    shading = radiance_and_jacobian(model, normals, lights, albedo, rough, view=view)
    ok = away_from_kinks(normals, lights, view)
    h = 1e-6
    step = np.zeros((len(normals), 2))
    step[:, 1] = h
    fd = (radiance(model, retract(normals, step), lights, albedo, rough, view=view)
          - radiance(model, retract(normals, -step), lights, albedo, rough, view=view)) / (2 * h)
    np.testing.assert_allclose(shading.d_normal[..., 1][ok], fd[ok], rtol=1e-6, atol=1e-8)
    fd_r = (radiance(model, normals, lights, albedo, rough + h, view=view)
            - radiance(model, normals, lights, albedo, rough - h, view=view)) / (2 * h)
    np.testing.assert_allclose(shading.d_roughness, fd_r, rtol=1e-5, atol=1e-8)


def test_tangent_basis_is_orthonormal_and_smooth_at_the_pole():
    rng = np.random.default_rng(3)
    normals = np.vstack([random_unit(rng, 200, 0.0), [[0.0, 0.0, 1.0]]])
    basis = tangent_basis(normals)
    gram = np.einsum("pic,pjc->pij", basis, basis)
    np.testing.assert_allclose(gram, np.broadcast_to(np.eye(2), gram.shape), atol=1e-12)
    np.testing.assert_allclose(np.einsum("pic,pc->pi", basis, normals), 0.0, atol=1e-12)
    np.testing.assert_allclose(basis[-1], [[1, 0, 0], [0, 1, 0]], atol=0)
    # turning by delta turns the normal by |delta| radians, to first order
    moved = retract(normals, np.full((len(normals), 2), 1e-4))
    angle = np.arccos(np.clip(np.sum(moved * normals, axis=1), -1, 1))
    np.testing.assert_allclose(angle, np.sqrt(2) * 1e-4, rtol=1e-4)


# ------------------------------------------------------------------ shadows, albedo, shapes


@pytest.mark.parametrize("model", MODELS)
def test_attached_shadows_are_zero_with_zero_derivatives(model):
    normals = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    lights = np.array([[-0.9, 0.0, np.sqrt(0.19)], [0.0, 0.0, -1.0], [0.6, 0.0, 0.8]])
    shading = radiance_and_jacobian(model, normals, lights, 0.7, ROUGH[model])
    assert shading.value[1, 0] == 0.0 and shading.value[0, 1] == 0.0  # n.l < 0
    assert np.all(shading.d_normal[1] == 0.0) and shading.d_albedo[0, 1] == 0.0
    assert np.all(shading.value[2] > 0.0) and np.all(np.isfinite(shading.d_normal))


@pytest.mark.parametrize("model", MODELS)
def test_albedo_linearity_is_as_declared(model, scene):
    normals, lights, _ = scene
    one = radiance(model, normals, lights, 0.4, ROUGH[model])
    two = radiance(model, normals, lights, 0.8, ROUGH[model])
    linear = np.allclose(two, 2.0 * one, rtol=1e-12, atol=0)
    assert linear == LINEAR_IN_ALBEDO[model]


@pytest.mark.parametrize("model", MODELS)
def test_cardinality_one_light_one_pixel_and_scalar_or_vector_parameters(model):
    normal = np.array([[0.0, 0.6, 0.8]])
    light = np.array([[0.0, 0.0, 1.0]])
    value = radiance(model, normal, light, 0.5, ROUGH[model])
    assert value.shape == (1, 1) and value.dtype == np.float64 and value[0, 0] > 0
    assert radiance(model, normal, light, np.array([0.5]), np.array([ROUGH[model]]))[0, 0] == value[0, 0]
    shading = radiance_and_jacobian(model, normal, light, 0.5, ROUGH[model])
    assert shading.d_normal.shape == (1, 1, 2)
    assert radiance(model, np.zeros((0, 3)), light, 0.5, ROUGH[model]).shape == (1, 0)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(model="phong"), "model"),
        (dict(normals=np.ones((4, 2))), "normals"),
        (dict(lights=np.ones(3)), "lights"),
        (dict(albedo=np.ones(5)), "albedo"),
        (dict(roughness=np.ones((2, 2))), "roughness"),
        (dict(model="fujii", roughness=1.5), "roughness"),
        (dict(model="oren-nayar", roughness=-0.1), "roughness"),
        (dict(normals=np.full((4, 3), np.nan)), "normals"),
        (dict(view=np.ones(2)), "view"),
    ],
)
def test_bad_input_raises_a_named_error(kwargs, message):
    args = dict(
        model="oren-nayar",
        normals=np.tile([0.0, 0.0, 1.0], (4, 1)),
        lights=np.array([[0.0, 0.0, 1.0]]),
        albedo=0.5,
        roughness=0.3,
        view=np.array([0.0, 0.0, 1.0]),
    )
    args.update(kwargs)
    with pytest.raises(PhotostereoError, match=message):
        radiance(**args)


def test_roughness_bounds_are_the_documented_units():
    assert ROUGHNESS_BOUNDS["fujii"] == (0.0, 1.0) and ROUGHNESS_BOUNDS["eon"] == (0.0, 1.0)
    assert ROUGHNESS_BOUNDS["oren-nayar"][1] == pytest.approx(np.pi / 2)
