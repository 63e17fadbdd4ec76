"""Synthetic calibration spheres with known lights, for the calibration tests.

A chrome sphere reflects small disk-shaped area lights and a dim surrounding
room; a matte sphere is Lambertian. Both are rendered by orthographic ray
casting (the ``_perspective`` renderers: through a pinhole camera) with supersampling (so the rim and the highlights are anti-aliased as
a real sensor integrates them) and quantised to 8 or 16 bits.
"""

from __future__ import annotations

import numpy as np


def random_lights(count: int, max_polar_deg: float = 60.0, seed: int = 0) -> np.ndarray:
    """(count, 3) float64 unit directions with polar angles between 5 deg and max_polar_deg."""
    rng = np.random.default_rng(seed)
    polar = np.radians(rng.uniform(5.0, max_polar_deg, count))
    azimuth = rng.uniform(0.0, 2 * np.pi, count)
    return np.column_stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)])


def _subsamples(shape, supersample):
    """Sub-pixel sample (row, col) grids: (H*s, W*s) each, in pixel-centre coordinates."""
    h, w = shape
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    rows = (np.arange(h)[:, None] + offsets[None, :]).ravel()
    cols = (np.arange(w)[:, None] + offsets[None, :]).ravel()
    return np.meshgrid(rows, cols, indexing="ij")


def _sphere_normals(rows, cols, centre, radius):
    x = (cols - centre[1]) / radius
    y = -(rows - centre[0]) / radius
    rho2 = x * x + y * y
    inside = rho2 < 1.0
    z = np.sqrt(np.clip(1.0 - rho2, 0.0, None))
    return np.stack([x, y, z], axis=-1), inside


def _box(values, shape, supersample):
    """Average supersampled values back to pixels."""
    h, w = shape
    return values.reshape(h, supersample, w, supersample, *values.shape[2:]).mean(axis=(1, 3))


def _quantise(radiance, bit_depth, rng, noise):
    scale = 255.0 if bit_depth == 8 else 65535.0
    values = radiance + (rng.normal(0.0, noise, radiance.shape) if noise else 0.0)
    dtype = np.uint8 if bit_depth == 8 else np.uint16
    return np.round(np.clip(values, 0.0, 1.0) * scale).astype(dtype)


def render_chrome(
    lights: np.ndarray,
    shape=(240, 260),
    centre=(120.0, 130.0),
    radius: float = 100.0,
    light_radius_deg: float = 3.0,
    peak: float = 1.4,
    room: float = 0.2,
    background: float = 0.02,
    bit_depth: int = 8,
    supersample: int = 4,
    noise: float = 0.002,
    seed: int = 0,
    extra_lights: np.ndarray | None = None,
):
    """Images of a chrome sphere, one per light.

    Parameters
    ----------
    lights : (K, 3) float
        Unit directions toward each light's centre.
    shape : (H, W)
    centre : (row, col) of the sphere, pixels.
    radius : float, pixels.
    light_radius_deg : float
        Angular radius of each disk light (soft edged over +-20%).
    peak : float
        Reflected radiance of a light over full scale (> 1 saturates the core).
    room : float
        Brightness of the reflected room (makes the sphere visible).
    background : float
    bit_depth : 8 or 16
    supersample : int
    noise : float
        Gaussian sensor noise, fraction of full scale.
    extra_lights : (K, 3) float, optional
        A second light in each image (to provoke the two-highlight error).

    Returns
    -------
    images : (K, H, W, 3) uint8 or uint16
    mask : (H, W) bool
        Pixels whose centre is on the sphere.
    """
    rng = np.random.default_rng(seed)
    rows, cols = _subsamples(shape, supersample)
    normals, inside = _sphere_normals(rows, cols, centre, radius)
    reflected = 2.0 * normals[..., 2:3] * normals - np.array([0.0, 0.0, 1.0])
    room_radiance = room * (0.8 + 0.2 * reflected[..., 1])
    alpha = np.radians(light_radius_deg)
    images = []
    for k, light in enumerate(np.asarray(lights, dtype=np.float64)):
        radiance = room_radiance.copy()
        for source in [light] + ([extra_lights[k]] if extra_lights is not None else []):
            angle = np.arccos(np.clip(reflected @ source, -1.0, 1.0))
            radiance += peak * np.clip((1.2 * alpha - angle) / (0.4 * alpha), 0.0, 1.0)
        radiance = np.where(inside, radiance, background)
        pixel = _box(radiance, shape, supersample)
        images.append(_quantise(np.repeat(pixel[..., None], 3, axis=2), bit_depth, rng, noise))
    h, w = shape
    rr, cc = np.mgrid[:h, :w]
    mask = (rr - centre[0]) ** 2 + (cc - centre[1]) ** 2 < radius**2
    return np.stack(images), mask


def render_matte(
    lights: np.ndarray,
    intensities: np.ndarray,
    shape=(200, 220),
    centre=(96.0, 112.0),
    radius: float = 80.0,
    albedo: float = 0.7,
    ambient: float = 0.0,
    background: float = 0.03,
    bit_depth: int = 16,
    supersample: int = 2,
    noise: float = 0.001,
    seed: int = 1,
):
    """Images of a Lambertian sphere under K lights of per-channel intensities.

    Parameters
    ----------
    lights : (K, 3) float
    intensities : (K, 3) float
    ambient : float
        Constant light added everywhere on the sphere.

    Returns
    -------
    images : (K, H, W, 3) uint8 or uint16
    mask : (H, W) bool
    """
    rng = np.random.default_rng(seed)
    rows, cols = _subsamples(shape, supersample)
    normals, inside = _sphere_normals(rows, cols, centre, radius)
    images = []
    for light, power in zip(np.asarray(lights, float), np.asarray(intensities, float)):
        shading = np.clip(normals @ light, 0.0, None) + ambient
        radiance = np.where(inside[..., None], albedo * shading[..., None] * power, background)
        images.append(_quantise(_box(radiance, shape, supersample), bit_depth, rng, noise))
    h, w = shape
    rr, cc = np.mgrid[:h, :w]
    mask = (rr - centre[0]) ** 2 + (cc - centre[1]) ** 2 < radius**2
    return np.stack(images), mask


def to_float(raw: np.ndarray):
    """Raw (K, H, W, C) integers to (fraction of full scale float32, saturated (K, H, W) bool)."""
    scale = 255.0 if raw.dtype == np.uint8 else 65535.0
    return raw.astype(np.float32) / np.float32(scale), (raw >= scale).any(axis=3)


def angular_errors_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K,) angles in degrees between rows of two (K, 3) unit-vector arrays."""
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0)))


def _perspective_hits(rows, cols, camera, centre):
    """Camera-frame unit rays through pixel (row, col) positions, the normals of a sphere
    of radius 1 at ``centre`` where they hit it, and whether they do."""
    k_inv = np.linalg.inv(np.asarray(camera, float))
    pix = np.stack([cols, rows, np.ones_like(rows)], axis=-1) @ k_inv.T
    rays = pix * np.array([1.0, -1.0, -1.0])
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    along = rays @ centre
    disc = along**2 - (centre @ centre - 1.0)
    depth = along - np.sqrt(np.clip(disc, 0, None))
    normals = depth[..., None] * rays - centre
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    return rays, normals, disc >= 0


def _render_perspective(lights, camera, centre, shape, radiance_of, background, supersample, noise, seed):
    """16-bit RGB images of a sphere of radius 1 at ``centre`` through a pinhole camera:
    ``radiance_of(rays, normals, light)`` on the sphere, ``background`` off it; and the
    mask of the pixels whose central ray hits it."""
    rng = np.random.default_rng(seed)
    rows, cols = _subsamples(shape, supersample)
    rays, normals, inside = _perspective_hits(rows, cols, camera, centre)
    images = []
    for light in np.asarray(lights, dtype=np.float64):
        pixel = _box(np.where(inside, radiance_of(rays, normals, light), background), shape, supersample)
        images.append(_quantise(np.repeat(pixel[..., None], 3, axis=2), 16, rng, noise))
    rr, cc = np.mgrid[:shape[0], :shape[1]].astype(np.float64)
    return np.stack(images), _perspective_hits(rr, cc, camera, centre)[2]


def render_matte_perspective(
    lights: np.ndarray,
    camera: np.ndarray,
    centre: np.ndarray,
    shape=(200, 240),
    albedo: float = 0.7,
    background: float = 0.03,
    supersample: int = 2,
    noise: float = 0.001,
    seed: int = 1,
):
    """A Lambertian sphere of radius 1 at ``centre`` (camera frame) under distant lights,
    seen by a pinhole camera; 16-bit.

    Returns
    -------
    images : (K, H, W, 3) uint16
    mask : (H, W) bool
        Pixels whose central ray hits the sphere.
    """
    def lambert(rays, normals, light):
        return albedo * np.clip(normals @ light, 0.0, None)

    return _render_perspective(lights, camera, centre, shape, lambert, background, supersample, noise, seed)


def render_chrome_perspective(
    lights: np.ndarray,
    camera: np.ndarray,
    centre: np.ndarray,
    shape=(200, 240),
    light_radius_deg: float = 3.0,
    peak: float = 0.7,
    room: float = 0.2,
    background: float = 0.02,
    supersample: int = 3,
    noise: float = 0.001,
    seed: int = 0,
):
    """A chrome sphere of radius 1 at ``centre`` (camera frame) seen by a pinhole camera; 16-bit.

    Returns
    -------
    images : (K, H, W, 3) uint16
    mask : (H, W) bool
        Pixels whose central ray hits the sphere.
    """
    alpha = np.radians(light_radius_deg)

    def mirror(rays, normals, light):
        reflected = rays - 2.0 * np.sum(rays * normals, axis=-1, keepdims=True) * normals
        angle = np.arccos(np.clip(reflected @ light, -1.0, 1.0))
        return room * (0.8 + 0.2 * reflected[..., 1]) + peak * np.clip((1.2 * alpha - angle) / (0.4 * alpha), 0.0, 1.0)

    return _render_perspective(lights, camera, centre, shape, mirror, background, supersample, noise, seed)
