"""Tests of photostereo.visibility: cast shadows and one-bounce interreflections of a height field,
against brute-force references and closed forms."""

import json
from pathlib import Path

import numpy as np
import pytest

from photostereo.conventions import normalize
from photostereo.errors import PhotostereoError
from photostereo.io import load_stack
from photostereo.reflectance import radiance
from photostereo.synthetic import bumps, ring_lights
from photostereo.visibility import cast_shadow_masks, interreflection


def bilinear(z, r, c):
    h, w = z.shape
    r0, c0 = min(max(int(np.floor(r)), 0), h - 2), min(max(int(np.floor(c)), 0), w - 2)
    fr, fc = r - r0, c - c0
    return ((1 - fr) * ((1 - fc) * z[r0, c0] + fc * z[r0, c0 + 1])
            + fr * ((1 - fc) * z[r0 + 1, c0] + fc * z[r0 + 1, c0 + 1]))


def shadow_reference(z, light, step=0.1):
    """Per pixel, walk toward the light in small steps until the ray leaves the image or clears the top."""
    h, w = z.shape
    lx, ly, lz = light
    horiz = np.hypot(lx, ly)
    out = np.zeros((h, w), dtype=bool)
    for r in range(h):
        for c in range(w):
            t = step
            while True:
                rr, cc = r - ly / horiz * t, c + lx / horiz * t
                ray = z[r, c] + lz / horiz * t
                if not (0 <= rr <= h - 1 and 0 <= cc <= w - 1) or ray > z.max():
                    break
                if bilinear(z, rr, cc) > ray + 1e-6:
                    out[r, c] = True
                    break
                t += step
    return out


def test_cast_shadows_agree_with_a_brute_force_ray_march():
    surface = bumps((24, 24), count=4, amplitude=8.0, width=3.5, seed=3)
    lights = ring_lights(4, polar_deg=55.0, phase_deg=20.0)
    fast = cast_shadow_masks(surface.height, lights, surface.mask)
    assert fast.mean() > 0.03  # the scene casts shadows
    for k, light in enumerate(lights):
        slow = shadow_reference(surface.height, light)
        # Pixels turned nearly away from the light are in attached shadow anyway: there
        # the fine walk's first steps graze the pixel's own slope.
        facing = surface.normals @ light > 0.25
        assert not (fast[k] & ~slow).any()  # no shadow the reference does not find
        # Unit steps may step over the tip of a ridge that the fine walk grazes: a few
        # pixels at the shadows' edges, never more.
        assert (fast[k] & slow & facing).sum() >= 0.9 * (slow & facing).sum()


def step_scene(wall=10.0, shape=(8, 40), edge=25):
    """A floor at z = 0 and a raised plateau of height ``wall`` from column ``edge`` on."""
    z = np.zeros(shape)
    z[:, edge:] = wall
    return z, np.ones(shape, dtype=bool)


@pytest.mark.parametrize("elevation_deg", [30.0, 45.0, 60.0])
def test_a_wall_casts_a_shadow_of_its_height_over_the_tangent_of_the_elevation(elevation_deg):
    wall, edge = 10.0, 25
    z, mask = step_scene(wall, edge=edge)
    e = np.radians(elevation_deg)
    toward_wall = np.array([[np.cos(e), 0.0, np.sin(e)]])  # the light behind the wall, from +x
    shadowed = cast_shadow_masks(z, toward_wall, mask)[0]
    length = wall / np.tan(e)
    distance = edge - np.arange(z.shape[1])  # columns from the foot of the wall
    expected = (distance > 0) & (distance < length - 1e-9)
    np.testing.assert_array_equal(shadowed, np.broadcast_to(expected, z.shape))
    # From the other side, or from straight above, nothing is shadowed.
    away = np.array([[-np.cos(e), 0.0, np.sin(e)], [0.0, 0.0, 1.0]])
    assert not cast_shadow_masks(z, away, mask).any()


def test_outside_the_mask_is_floor_and_never_shadowed():
    z, mask = step_scene()
    mask[:, 30:] = False  # the plateau's far half is not part of the object
    z = np.where(mask, z, np.nan)
    shadowed = cast_shadow_masks(z, np.array([[1.0, 0.0, 1.0]]) / np.sqrt(2), mask)[0]
    assert not shadowed[~mask].any() and shadowed[:, 16:25].all() and not shadowed[:, :16].any()


def bounce_reference(z, normals, albedo, lights, mask, tolerance=0.5, step=0.1):
    """Every pixel pair, point to point: rho_p sum_q I_q cos_p cos_q A_q / (pi max(r^2, A_q)) V(p, q)."""
    h, w = z.shape
    pixels = list(zip(*np.nonzero(mask)))
    direct = np.maximum(np.einsum("kd,hwd->khw", lights, normals), 0.0) * albedo
    out = np.zeros((len(lights), h, w))
    for rp, cp in pixels:
        p = np.array([cp, h - 1 - rp, z[rp, cp]], float)
        for rq, cq in pixels:
            q = np.array([cq, h - 1 - rq, z[rq, cq]], float)
            d = q - p
            area = 1.0 / normals[rq, cq, 2]
            r2 = max(d @ d, area)
            cos_p, cos_q = normals[rp, cp] @ d / np.sqrt(r2), -normals[rq, cq] @ d / np.sqrt(r2)
            if cos_p <= 0 or cos_q <= 0:
                continue
            ts = np.arange(step, 1.0, step / max(np.hypot(rq - rp, cq - cp), 1.0))
            if any(bilinear(z, rp + t * (rq - rp), cp + t * (cq - cp)) > p[2] + t * d[2] + tolerance for t in ts):
                continue
            out[:, rp, cp] += direct[:, rq, cq] * cos_p * cos_q * area / (np.pi * r2)
    return out * albedo


def test_one_bounce_agrees_with_every_pixel_pair_summed_by_hand():
    surface = bumps((10, 10), count=3, amplitude=4.0, width=2.5, seed=1)
    lights = ring_lights(3, polar_deg=40.0)
    albedo = np.linspace(0.4, 0.8, 100).reshape(10, 10)
    fast = interreflection(surface.height, surface.normals, albedo, lights, surface.mask, patch=1)
    slow = bounce_reference(surface.height, surface.normals, albedo, lights, surface.mask)
    assert slow.max() > 1e-3  # the dents do light each other
    assert np.abs(fast - slow).max() <= 0.02 * slow.max()


def spherical_bowl(radius=20.0, shape=(48, 48)):
    h, w = shape
    rows, cols = np.mgrid[0:h, 0:w]
    x, y = cols - (w - 1) / 2, (h - 1 - rows) - (h - 1) / 2
    mask = x**2 + y**2 < (0.97 * radius) ** 2
    depth = np.sqrt(np.maximum(radius**2 - x**2 - y**2, 0.0))
    normals = normalize(np.stack([-x, -y, depth], axis=-1))  # toward the sphere's centre
    return np.where(mask, -depth, np.nan), np.where(mask[..., None], normals, np.nan), mask


@pytest.mark.parametrize(("stride", "patch"), [(1, 2), (2, 1), (3, 1)])
def test_inside_a_sphere_every_point_gets_the_same_share_of_the_emitted_light(stride, patch):
    # Inside a sphere of radius R, cos_p cos_q / r^2 = 1 / (4 R^2) for any two points, so each
    # point receives sum_q I_q A_q / (4 pi R^2): the same everywhere; also where the light is
    # exchanged between every 2nd or 3rd row and column only, and interpolated between them.
    radius, rho = 20.0, 0.6
    height, normals, mask = spherical_bowl(radius)
    light = np.array([[0.0, 0.0, 1.0]])
    bounced = interreflection(height, normals, np.full(mask.shape, rho), light, mask, patch=patch, stride=stride)[0]
    emitted = (rho * normals[mask][:, 2] / normals[mask][:, 2]).sum()  # I_q A_q with A_q = 1 / n_z
    expected = rho * emitted / (4 * np.pi * radius**2)
    inner = mask & (np.hypot(*np.mgrid[-23.5:24.5, -23.5:24.5]) < 0.8 * radius)
    np.testing.assert_allclose(bounced[inner], expected, rtol=0.05)


@pytest.mark.parametrize("scene", ["bowl", "grooves"])
def test_a_strided_bounce_stays_close_to_the_full_one(scene):
    """Every 2nd row and column, patches of the same size in pixels: the bounced light within
    a few percent of the full computation (bowl 0.3%, grooves 4.2% mean absolute deviation
    when written), at a quarter of the receivers and emitters; colour channels at once."""
    folder = GI_RENDERS / scene
    stack = load_stack(folder)
    normals = np.load(folder / "truth" / "normals.npy").astype(np.float64)
    height = np.load(folder / "truth" / "height.npy").astype(np.float64)
    lights, mask = stack.light_directions[::4], stack.mask
    shadowed = cast_shadow_masks(height, lights, mask)
    albedo = np.stack([np.full(mask.shape, 0.3), np.full(mask.shape, 0.6)], axis=-1)
    full = interreflection(height, normals, albedo, lights, mask, shadowed, patch=4)
    strided = interreflection(height, normals, albedo, lights, mask, shadowed, patch=2, stride=2)
    assert strided.shape == full.shape == (len(lights),) + mask.shape + (2,) and strided.dtype == np.float32
    # each channel's light reflected twice by its own albedo: twice the albedo, four times the light
    np.testing.assert_allclose(full[..., 1], 4 * full[..., 0], rtol=1e-5, atol=1e-9)
    deviation = np.abs(strided - full)[:, mask].mean() / full[:, mask].mean()
    assert full[:, mask].mean() > 0.005 and deviation < 0.08
    assert not strided[:, ~mask].any()


def test_a_plane_sends_no_light_to_itself():
    z = np.zeros((16, 16))
    normals = np.broadcast_to([0.0, 0.0, 1.0], (16, 16, 3))
    mask = np.ones((16, 16), dtype=bool)
    bounced = interreflection(z, normals, np.full((16, 16, 3), 0.7), ring_lights(4), mask)
    assert bounced.shape == (4, 16, 16, 3) and not bounced.any()


def test_bad_input_names_the_argument():
    z, mask = step_scene()
    with pytest.raises(PhotostereoError, match="lights"):
        cast_shadow_masks(z, np.ones((2, 2)), mask)
    with pytest.raises(PhotostereoError, match="height"):
        cast_shadow_masks(z[:4], ring_lights(2), mask)
    with pytest.raises(PhotostereoError, match="patch"):
        interreflection(z, np.zeros(z.shape + (3,)), np.ones(z.shape), ring_lights(2), mask, patch=0)


GI_RENDERS = Path(__file__).parent / "data" / "gi"


@pytest.mark.parametrize("scene", ["grooves", "bowl"])
def test_one_bounce_accounts_for_the_light_cycles_adds_to_the_direct_shading(scene):
    # benchmarks/render_gi.py's renders: the light beyond the direct Fujii shading of the true
    # surface, on the lit observations, is the interreflected light the estimate must match.
    folder = GI_RENDERS / scene
    stack = load_stack(folder)
    params = json.loads((folder / "truth" / "scene.json").read_text())
    normals = np.load(folder / "truth" / "normals.npy").astype(np.float64)
    height = np.load(folder / "truth" / "height.npy").astype(np.float64)
    lights, mask, r = stack.light_directions, stack.mask, params["roughness_fujii_r"]
    shadowed = cast_shadow_masks(height, lights, mask)
    direct = np.zeros(shadowed.shape)
    direct[:, mask] = radiance("fujii", normals[mask], lights, params["albedo"], r)
    # A plane of the render's albedo facing a light reads this (render_gi's normalisation).
    facing_value = params["albedo"] * np.pi / (np.pi + 0.904 * r)
    bounced = interreflection(height, normals, np.full(mask.shape, facing_value), lights, mask, shadowed, patch=8)
    lit = ~shadowed & (direct > 0.05)
    excess = (stack.grey() - direct)[lit]
    assert excess.mean() > 0.01  # the renders do hold interreflected light
    # Subtracting the estimate leaves at most half the excess's energy (render noise and the
    # patches' coarseness keep it from vanishing).
    assert np.mean((excess - bounced[lit]) ** 2) < 0.5 * np.mean(excess ** 2)
    assert 0.8 < bounced[lit].mean() / excess.mean() < 1.3


@pytest.mark.parametrize("scene", ["bowl", "egg_crate", "grooves"])
def test_auto_finds_the_roughness_of_the_gi_renders(scene):
    """Rough concave surfaces with interreflections and cast shadows: auto's error is at most a
    third of robust Lambertian's. Old code: bowl 6.57 deg (the held-out check declined Fujii,
    4.1% ahead, for lobes) and grooves 14.67 (roughness declined), against 6.21 and 14.51."""
    from photostereo.estimate import ROUGH_MODELS, estimate_normals
    from photostereo.evaluate import angular_error

    folder = GI_RENDERS / scene
    stack = load_stack(folder)
    truth = np.load(folder / "truth" / "normals.npy").astype(np.float64)
    errors = {}
    for model in ("auto", "lambertian-robust"):
        est = estimate_normals(stack, model)
        errors[model] = float(angular_error(est.normals, truth, stack.mask)[stack.mask].mean())
        if model == "auto":
            assert est.info["model"] in ROUGH_MODELS
    assert errors["auto"] <= errors["lambertian-robust"] / 3.0
