"""Synthetic benchmark scenes: one rough sphere, varied one factor at a time.

A :class:`SceneSpec` says everything about a scene; :func:`build_scene` renders
it (qualitative Oren-Nayar unless told otherwise) and returns the stack the
solvers see together with the truth. The perturbations that the renderer does
not do itself (cast-shadow-like occlusions, calibration error, near-coplanar
and view-centred geometry) are applied here.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from photostereo import synthetic
from photostereo.conventions import normalize
from photostereo.errors import PhotostereoError


@dataclass(frozen=True)
class SceneSpec:
    """A synthetic scene.

    Attributes
    ----------
    size : int
        Image side, pixels.
    sigma : float
        Roughness of the render (sigma radians, or r for Fujii/EON renders).
    model : str
        Reflectance model of the render.
    lights : int
        Number of lights.
    spread_deg : float
        Lights are drawn uniformly within a cone of this half-angle about the view.
    light_layout : {"cone", "grid", "coplanar"}
        ``grid``: DiLiGenT-like 12 x 8 grid (``lights`` must be 96); ``coplanar``:
        lights along the x-z great circle, alternately ``coplanar_deg`` above and
        below it.
    coplanar_deg : float
    noise : float
        Gaussian noise, fraction of full scale.
    specular : float
        Blinn-Phong highlight weight (shininess 50) added to the diffuse signal.
    saturated : float
        Fraction of the lit observations pushed past full scale (by raising the
        exposure); 0 for none.
    occluded : float
        Fraction of the lit observations replaced by black plus noise, as cast
        shadows would be.
    cap_deg : float or None
        Keep only the normals within this angle of the view direction (a flat
        spherical cap filling the image); None for the whole hemisphere.
    light_error_deg : float
        Each light direction given to the solver is rotated by this angle
        (random axis) from the one that rendered the images.
    bit_depth : int
    seed : int
    """

    size: int = 48
    sigma: float = 0.4
    model: str = "oren-nayar"
    lights: int = 32
    spread_deg: float = 45.0
    light_layout: str = "cone"
    coplanar_deg: float = 0.0
    noise: float = 0.002
    specular: float = 0.0
    saturated: float = 0.0
    occluded: float = 0.0
    cap_deg: float | None = None
    light_error_deg: float = 0.0
    bit_depth: int = 16
    seed: int = 0

    def with_(self, **changes) -> "SceneSpec":
        return replace(self, **changes)


@dataclass
class BuiltScene:
    """A rendered scene: the stack the solver sees and the figures of what was done to it.

    Attributes
    ----------
    stack : ImageStack
        Ground-truth normals included.
    truth_roughness : float
    light_condition : float
        Condition number of the (true) light matrix.
    shadowed : float
        Fraction of masked observations dark (attached or cast shadow).
    saturated : float
        Fraction of masked observations at full scale.
    refused : str or None
        The loader's error when it refuses these lights (rank-deficient or
        nearly coplanar); the stack is then built past that check, so that the
        solvers' own behaviour can still be measured.
    """

    stack: object
    truth_roughness: float
    light_condition: float
    shadowed: float
    saturated: float
    refused: str | None = None


def _cap_surface(size: int, cap_deg: float) -> synthetic.Surface:
    """A spherical cap whose normals stay within ``cap_deg`` of the view, filling the image."""
    disk = 0.45 * size
    radius = disk / np.sin(np.radians(cap_deg))
    full = synthetic.sphere((size, size), radius=radius)
    rows, cols = np.mgrid[0:size, 0:size]
    centre = (size - 1) / 2.0
    mask = full.mask & ((rows - centre) ** 2 + (cols - centre) ** 2 < disk ** 2)
    normals = np.where(mask[..., None], full.normals, np.nan)
    return synthetic.Surface(height=np.where(mask, full.height, np.nan), normals=normals, mask=mask)


def _lights(spec: SceneSpec) -> np.ndarray:
    if spec.light_layout == "grid":
        return synthetic.grid_lights()
    if spec.light_layout == "coplanar":
        azimuth = np.radians(np.linspace(-60.0, 60.0, spec.lights))
        tilt = np.radians(spec.coplanar_deg) * np.where(np.arange(spec.lights) % 2 == 0, 1.0, -1.0)
        return normalize(np.stack([np.sin(azimuth) * np.cos(tilt), np.sin(tilt),
                                   np.cos(azimuth) * np.cos(tilt)], axis=1))
    return synthetic.cone_lights(spec.lights, spec.spread_deg, seed=spec.seed + 11)


def perturb_directions(lights: np.ndarray, angle_deg: float, seed: int) -> np.ndarray:
    """(K, 3) unit directions each rotated by exactly ``angle_deg`` about a random perpendicular axis."""
    if angle_deg == 0:
        return lights.copy()
    rng = np.random.default_rng(seed)
    random = rng.standard_normal(lights.shape)
    tangent = normalize(random - np.sum(random * lights, axis=1, keepdims=True) * lights)
    a = np.radians(angle_deg)
    return normalize(np.cos(a) * lights + np.sin(a) * tangent)


def _exposure_for(spec: SceneSpec, surface, lights) -> float:
    """The gain that pushes ``spec.saturated`` of the lit observations past full scale."""
    if spec.saturated <= 0:
        return 1.0
    clean = synthetic.render(surface, lights, model=spec.model, roughness=spec.sigma,
                             specular=spec.specular, bit_depth=16)
    values = clean.raw_images[:, surface.mask, 0].astype(np.float64) / 65535.0
    lit = values[values > 0]
    return float(1.0 / np.quantile(lit, 1.0 - spec.saturated))


def build_scene(spec: SceneSpec) -> BuiltScene:
    """Render a :class:`SceneSpec`.

    Returns
    -------
    scene : BuiltScene
    """
    from photostereo.estimate.lambertian import light_condition_number

    surface = synthetic.sphere((spec.size, spec.size)) if spec.cap_deg is None else _cap_surface(spec.size, spec.cap_deg)
    lights = _lights(spec)
    gain = _exposure_for(spec, surface, lights)
    scene = synthetic.render(surface, lights, model=spec.model, roughness=spec.sigma, albedo=0.7,
                             intensities=np.full((len(lights), 1), gain), specular=spec.specular,
                             noise=spec.noise, bit_depth=spec.bit_depth, seed=spec.seed)
    if spec.occluded > 0:
        _occlude(scene, spec)
    try:
        stack, refused = scene.to_stack(), None
    except PhotostereoError as exc:
        stack, refused = _unchecked_stack(scene), str(exc)
    if spec.light_error_deg:
        stack = stack.with_lights(perturb_directions(lights, spec.light_error_deg, spec.seed + 7))
    m = stack.mask
    return BuiltScene(stack=stack, truth_roughness=spec.sigma,
                      light_condition=light_condition_number(lights),
                      shadowed=float(stack.dark[:, m].mean()), saturated=float(stack.saturated[:, m].mean()),
                      refused=refused)


def _unchecked_stack(scene):
    """The scene's stack without the loader's light-set check (the images do not depend on it)."""
    from photostereo.stack import ImageStack

    lights = scene.light_directions
    scene.light_directions = synthetic.cone_lights(len(lights), 45.0)
    try:
        stack = scene.to_stack()
    finally:
        scene.light_directions = lights
    return ImageStack(**{**stack.__dict__, "light_directions": lights})


def _occlude(scene, spec: SceneSpec) -> None:
    """Black out (to noise level) a random fraction of the lit observations, in place."""
    rng = np.random.default_rng(spec.seed + 3)
    scale = 65535.0 if spec.bit_depth == 16 else 255.0
    raw = scene.raw_images[:, scene.mask, :]  # (K, P, C) copy
    lit = raw[..., 0] > 0
    hit = lit & (rng.random(lit.shape) < spec.occluded)
    floor = np.clip(np.round(rng.normal(0.0, spec.noise * scale, hit.sum())), 0, scale)
    raw[hit] = floor[:, None].astype(raw.dtype)
    scene.raw_images[:, scene.mask, :] = raw
