"""Synthetic stacks with known truth: surfaces, lights, albedo, reflectance, shadows, noise.

Everything here is in the camera frame of :mod:`photostereo.conventions`.
Rendering goes through :func:`photostereo.reflectance.radiance`, so every
reflectance model can be rendered as well as fitted.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from photostereo.conventions import check_array, gradients_to_normals, normalize, pixel_to_camera_xy
from photostereo.errors import PhotostereoError

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = [
    "Surface", "SyntheticScene", "sphere", "bumps", "revolution", "stepped_planes", "grid_lights", "ring_lights",
    "cone_lights", "cast_shadow_masks", "textured_albedo", "render", "write_scene"
]


@dataclass
class Surface:
    """A height field with its exact normals.

    Attributes
    ----------
    height : (H, W) float64
        z in pixel units, NaN outside the mask.
    normals : (H, W, 3) float64
        Unit normals, NaN outside the mask.
    mask : (H, W) bool

    References
    ----------
    .. [1] The camera frame of the README, section "Notation and conventions".

    Examples
    --------
    >>> from photostereo import synthetic
    >>> surface = synthetic.sphere((16, 16))
    >>> surface.height.shape, surface.normals.shape, int(surface.mask.sum())
    ((16, 16), (16, 16, 3), 164)
    """

    height: np.ndarray
    normals: np.ndarray
    mask: np.ndarray


def _surface(height, p, q, mask) -> Surface:
    normals = gradients_to_normals(np.where(mask, p, 0.0), np.where(mask, q, 0.0))
    normals[~mask] = np.nan
    return Surface(height=np.where(mask, height, np.nan), normals=normals, mask=mask)


def _grid(shape):
    h, w = shape
    rows, cols = np.mgrid[0:h, 0:w]
    x, y = pixel_to_camera_xy(rows, cols, h)
    return x - (w - 1) / 2.0, y - (h - 1) / 2.0


def sphere(shape=(128, 128), radius: float | None = None, center=(0.0, 0.0)) -> Surface:
    """A hemisphere facing the camera.

    Parameters
    ----------
    shape : (H, W)
    radius : float, optional
        In pixels; 45% of the smaller side by default.
    center : (x, y)
        Offset of the centre from the image centre, camera frame, pixels.

    References
    ----------
    .. [1] The camera frame of the README, section "Notation and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> surface = synthetic.sphere((16, 16))
    >>> np.round(surface.normals[7, 7], 3).tolist(), round(float(np.nanmax(surface.height)), 2)
    ([-0.069, 0.069, 0.995], 7.17)
    """
    radius = radius or 0.45 * min(shape)
    x, y = _grid(shape)
    x, y = x - center[0], y - center[1]
    r2 = x ** 2 + y ** 2
    # Stay a little inside the limb, where the slope is finite.
    mask = r2 < (0.995 * radius) ** 2
    z = np.sqrt(np.maximum(radius ** 2 - r2, 1e-12))
    return _surface(z, -x / z, -y / z, mask)


def bumps(shape=(128, 128), count: int = 12, amplitude: float = 10.0, width: float = 12.0,
          seed: int = 0, mask: np.ndarray | None = None) -> Surface:
    """Smooth random Gaussian bumps and dents on a plane (exact gradients).

    Parameters
    ----------
    shape : (H, W)
    count : int
        Number of bumps.
    amplitude : float
        Largest bump height, pixels (signs random).
    width : float
        Typical Gaussian standard deviation, pixels.
    seed : int
    mask : (H, W) bool, optional
        All pixels by default.

    References
    ----------
    .. [1] The camera frame of the README, section "Notation and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> surface = synthetic.bumps((32, 32), count=4, amplitude=3.0, width=5.0)
    >>> bool(surface.mask.all()), round(float(np.ptp(surface.height)), 2)
    (True, 4.68)
    """
    rng = np.random.default_rng(seed)
    x, y = _grid(shape)
    h, w = shape
    z = np.zeros(shape)
    p = np.zeros(shape)
    q = np.zeros(shape)
    for _ in range(count):
        cx, cy = rng.uniform(-0.4 * w, 0.4 * w), rng.uniform(-0.4 * h, 0.4 * h)
        a = amplitude * rng.uniform(0.4, 1.0) * rng.choice([-1.0, 1.0])
        s = width * rng.uniform(0.6, 1.4)
        g = a * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s ** 2))
        z += g
        p += -g * (x - cx) / s ** 2
        q += -g * (y - cy) / s ** 2
    mask = np.ones(shape, bool) if mask is None else check_array("mask", mask, tuple(shape), dtype_kind="b")
    return _surface(z, p, q, mask)


def revolution(shape=(160, 128), profile=None) -> Surface:
    """A surface of revolution about the vertical (y) axis, like a vase.

    Parameters
    ----------
    shape : (H, W)
    profile : callable, optional
        ``radius(t)`` for t in [-1, 1] from bottom to top, in units of half the
        width, with its derivative as ``profile(t, derivative=True)``. A vase
        ``0.55 + 0.25 sin(2.5 t)`` by default.

    Returns
    -------
    surface : Surface
        Masked to the visible body (99% of the radius, 95% of the height).

    References
    ----------
    .. [1] The camera frame of the README, section "Notation and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> surface = synthetic.revolution((40, 32))
    >>> int(surface.mask.sum()), round(float(np.nanmax(surface.height)), 2)
    (644, 12.39)
    >>> np.round(surface.normals[20, 16], 3).tolist()
    [0.054, -0.444, 0.894]
    """
    h, w = shape
    half_w, half_h = (w - 1) / 2.0, (h - 1) / 2.0
    x, y = _grid(shape)
    t = y / half_h

    def vase(t, derivative=False):
        return 0.25 * 2.5 * np.cos(2.5 * t) if derivative else 0.55 + 0.25 * np.sin(2.5 * t)

    profile = profile or vase
    radius = profile(t) * half_w
    dradius_dy = profile(t, derivative=True) * half_w / half_h
    mask = (np.abs(x) < 0.99 * radius) & (np.abs(t) < 0.95)
    z = np.sqrt(np.maximum(radius ** 2 - x ** 2, 1e-12))
    return _surface(z, -x / z, radius * dradius_dy / z, mask)


def stepped_planes(shape, planes, edges) -> tuple[Surface, np.ndarray]:
    """Planes side by side along x, with a height jump at each edge between them.

    Parameters
    ----------
    shape : (H, W)
    planes : sequence of (p, q, offset)
        Plane k is ``z = p x + q y + offset`` in camera-frame pixel coordinates
        (``x`` = column, ``y = H - 1 - row``, not centred).
    edges : sequence of float
        Increasing x at which the next plane starts (``len(planes) - 1`` values).

    Returns
    -------
    surface : Surface
        Full mask.
    segment : (H, W) int64
        The plane of each pixel.

    References
    ----------
    .. [1] The camera frame of the README, section "Notation and conventions".

    Examples
    --------
    >>> from photostereo import synthetic
    >>> surface, segment = synthetic.stepped_planes((4, 8), [(0.0, 0.0, 0.0), (0.0, 0.0, 5.0)], [4])
    >>> segment[0].tolist(), float(surface.height[0, 4] - surface.height[0, 3])
    ([0, 0, 0, 0, 1, 1, 1, 1], 5.0)
    """
    h, w = shape
    rows, cols = np.mgrid[0:h, 0:w]
    x, y = pixel_to_camera_xy(rows, cols, h)
    segment = np.digitize(x, edges)
    z, p, q = (np.zeros((h, w)) for _ in range(3))
    for k, (pk, qk, offset) in enumerate(planes):
        part = segment == k
        z[part] = (pk * x + qk * y + offset)[part]
        p[part], q[part] = pk, qk
    return _surface(z, p, q, np.ones((h, w), bool)), segment


# --------------------------------------------------------------------------- lights


def grid_lights(cols: int = 12, rows: int = 8, max_polar_deg: float = 42.0) -> np.ndarray:
    """Lights on a planar grid facing the object, as in DiLiGenT (12 x 8 = 96).

    Returns
    -------
    lights : (rows * cols, 3) float64 unit
        Ordered column by column, as DiLiGenT's.

    References
    ----------
    .. [1] Shi, B., Wu, Z., Mo, Z., Duan, D., Yeung, S.-K., & Tan, P. (2016). A benchmark
           dataset and evaluation for non-Lambertian and uncalibrated photometric stereo.
           CVPR 2016, 3707-3716; extended in IEEE TPAMI 41(2), 2019.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> lights = synthetic.grid_lights()
    >>> lights.shape, round(float(np.degrees(np.arccos(lights[:, 2].min()))), 1)
    ((96, 3), 39.2)
    """
    extent = np.tan(np.radians(max_polar_deg)) / np.sqrt(2)
    xs = np.linspace(-extent, extent, cols)
    ys = np.linspace(-extent * rows / cols * 1.2, extent * rows / cols * 1.2, rows)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    return normalize(np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)], axis=1))


def ring_lights(count: int = 12, polar_deg: float = 40.0, phase_deg: float = 0.0) -> np.ndarray:
    """(count, 3) unit lights evenly around a cone of the given polar angle.

    References
    ----------
    .. [1] The camera frame of the README, section "Notation and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> np.round(synthetic.ring_lights(4, polar_deg=30.0), 3).tolist()
    [[0.5, 0.0, 0.866], [0.0, 0.5, 0.866], [-0.5, 0.0, 0.866], [-0.0, -0.5, 0.866]]
    """
    phi = np.radians(phase_deg) + np.linspace(0, 2 * np.pi, count, endpoint=False)
    th = np.radians(polar_deg)
    return np.stack([np.sin(th) * np.cos(phi), np.sin(th) * np.sin(phi), np.full(count, np.cos(th))], axis=1)


def cone_lights(count: int = 24, half_angle_deg: float = 45.0, seed: int = 0) -> np.ndarray:
    """(count, 3) unit lights drawn uniformly (by solid angle) within a cone about +z.

    References
    ----------
    .. [1] The camera frame of the README, section "Notation and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> lights = synthetic.cone_lights(100, half_angle_deg=45.0)
    >>> lights.shape, bool((lights[:, 2] >= np.cos(np.radians(45.0)) - 1e-12).all())
    ((100, 3), True)
    """
    rng = np.random.default_rng(seed)
    cos_max = np.cos(np.radians(half_angle_deg))
    cz = rng.uniform(cos_max, 1.0, count)
    phi = rng.uniform(0, 2 * np.pi, count)
    sz = np.sqrt(1 - cz ** 2)
    return np.stack([sz * np.cos(phi), sz * np.sin(phi), cz], axis=1)


# -------------------------------------------------------------------------- shadows


# The renderer's cast shadows are the visibility module's, which the shape-aware
# reconstruction computes from a recovered height.
from photostereo.visibility import cast_shadow_masks  # noqa: E402


# ------------------------------------------------------------------------ rendering


@dataclass
class SyntheticScene:
    """A rendered stack with its truth kept apart.

    Attributes
    ----------
    raw_images : (K, H, W, C) uint8 or uint16
        What a camera would save: light intensities applied, noise, quantised.
    light_directions : (K, 3) float64
    light_intensities : (K, C) float64
    mask : (H, W) bool
    normals : (H, W, 3) float64
        Ground truth, NaN outside the mask.
    albedo : (H, W, C) float64
    roughness : (H, W) float64
        sigma (radians) for the Oren-Nayar models, r in [0, 1] for Fujii/EON.
    height : (H, W) float64
    model : str
    params : dict

    References
    ----------
    .. [1] The DiLiGenT folder layout of the README, section "Using it" (the ``STACK``
           table).

    Examples
    --------
    >>> from photostereo import synthetic
    >>> scene = synthetic.render(synthetic.sphere((16, 16)), synthetic.ring_lights(6), bit_depth=8)
    >>> scene.raw_images.shape, scene.raw_images.dtype.name, scene.to_stack().num_lights
    ((6, 16, 16, 1), 'uint8', 6)
    """

    raw_images: np.ndarray
    light_directions: np.ndarray
    light_intensities: np.ndarray
    mask: np.ndarray
    normals: np.ndarray
    albedo: np.ndarray
    roughness: np.ndarray
    height: np.ndarray
    model: str
    params: dict = field(default_factory=dict)

    def to_stack(self):
        """The scene as an :class:`~photostereo.stack.ImageStack`, as the loader would build it."""
        from photostereo.io import build_stack

        return build_stack(list(self.raw_images), self.light_directions, self.light_intensities,
                           self.mask, self.normals.astype(np.float32),
                           source={"layout": "synthetic", **self.params})


def textured_albedo(shape, channels: int = 3, seed: int = 0, low: float = 0.3, high: float = 0.9) -> np.ndarray:
    """A smooth random albedo texture, (H, W, C) float64 in [low, high].

    References
    ----------
    .. [1] The camera frame of the README, section "Notation and conventions".

    Examples
    --------
    >>> from photostereo import synthetic
    >>> albedo = synthetic.textured_albedo((16, 16), channels=3, low=0.3, high=0.9)
    >>> albedo.shape, round(float(albedo.min()), 3), round(float(albedo.max()), 3)
    ((16, 16, 3), 0.3, 0.9)
    """
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    tex = gaussian_filter(rng.standard_normal((shape[0], shape[1], channels)), sigma=(4, 4, 0))
    tex -= tex.min(axis=(0, 1))
    tex /= np.maximum(tex.max(axis=(0, 1)), 1e-12)
    return low + (high - low) * tex


def render(
    surface: Surface,
    lights: np.ndarray,
    *,
    model: str = "lambertian",
    albedo=0.7,
    roughness=0.0,
    intensities: np.ndarray | None = None,
    channels: int = 1,
    shadows: str = "attached",
    specular: float = 0.0,
    shininess: float = 50.0,
    noise: float = 0.0,
    bit_depth: int = 16,
    seed: int = 0,
) -> SyntheticScene:
    """Render a stack of a surface under known lights.

    Parameters
    ----------
    surface : Surface
    lights : (K, 3) float
        Unit directions toward the lights.
    model : str
        A reflectance model of :data:`photostereo.reflectance.MODELS`.
    albedo : float or (H, W) or (H, W, C) float
    roughness : float or (H, W) float
        sigma in radians (Oren-Nayar models) or r in [0, 1] (Fujii, EON).
    intensities : (K, C) float, optional
        Per-light, per-channel intensities applied before quantisation.
    channels : int
        1 (grey) or 3 (RGB); taken from ``albedo`` or ``intensities`` when they say.
    shadows : {"attached", "cast"}
        Attached shadows always; "cast" adds shadows cast by the surface.
    specular : float
        Weight of a Blinn-Phong highlight added to the diffuse signal (0: none).
    shininess : float
        Blinn-Phong exponent.
    noise : float
        Standard deviation of additive Gaussian noise, as a fraction of full scale.
    bit_depth : {8, 16}
    seed : int

    Returns
    -------
    scene : SyntheticScene
        Saturated values clip at full scale.

    References
    ----------
    .. [1] The camera frame of the README, section "Notation and conventions".
    .. [2] Blinn, J. F. (1977). Models of light reflection for computer synthesized
           pictures. Proceedings of SIGGRAPH '77, 192-198.

    Examples
    --------
    >>> from photostereo import synthetic
    >>> scene = synthetic.render(synthetic.sphere((16, 16)), synthetic.ring_lights(6), albedo=0.5)
    >>> int(scene.raw_images[:, 7, 7, 0].max()), round(0.5 * 65535 * float(scene.light_directions[:, 2].max()))
    (26978, 25101)
    """
    from photostereo.reflectance import radiance

    if bit_depth not in (8, 16):
        raise PhotostereoError(f"bit_depth: must be 8 or 16, got {bit_depth}")
    if shadows not in ("attached", "cast"):
        raise PhotostereoError(f"shadows: must be 'attached' or 'cast', got {shadows!r}")
    lights = normalize(check_array("lights", lights, (None, 3), dtype_kind="f", finite=True))
    mask = surface.mask
    h, w = mask.shape
    albedo = np.asarray(albedo, dtype=np.float64)
    if albedo.ndim == 3:
        channels = albedo.shape[2]
    if intensities is not None:
        intensities = np.asarray(intensities, dtype=np.float64)
        channels = intensities.shape[1]
    if albedo.ndim < 3:
        albedo = np.broadcast_to(albedo if albedo.ndim == 2 else np.full((h, w), float(albedo)), (h, w))
        albedo = np.repeat(albedo[:, :, None], channels, axis=2)
    if intensities is None:
        intensities = np.ones((len(lights), channels))
    rough = np.broadcast_to(np.asarray(roughness, dtype=np.float64), (h, w))
    n = surface.normals[mask]
    signal = np.zeros((len(lights), int(mask.sum()), channels))
    for c in range(channels):
        signal[:, :, c] = radiance(model, n, lights, albedo[mask][:, c], rough[mask])
    if specular > 0:
        half = normalize(lights + np.array([0.0, 0.0, 1.0]))
        spec = np.maximum(half @ n.T, 0.0) ** shininess * (lights @ n.T > 0)
        signal += specular * spec[:, :, None]
    if shadows == "cast":
        cast = cast_shadow_masks(surface.height, lights, mask)[:, mask]
        signal[cast] = 0.0
    signal *= intensities[:, None, :]
    scale = 65535.0 if bit_depth == 16 else 255.0
    rng = np.random.default_rng(seed)
    values = signal * scale
    if noise > 0:
        values = values + rng.normal(0.0, noise * scale, values.shape)
    raw = np.zeros((len(lights), h, w, channels), dtype=np.uint16 if bit_depth == 16 else np.uint8)
    raw[:, mask, :] = np.clip(np.round(values), 0, scale).astype(raw.dtype)
    albedo_gt = np.where(mask[:, :, None], albedo, np.nan)
    return SyntheticScene(
        raw_images=raw, light_directions=lights, light_intensities=intensities, mask=mask,
        normals=surface.normals, albedo=albedo_gt, roughness=np.where(mask, rough, np.nan),
        height=surface.height, model=model,
        params={"model": model, "shadows": shadows, "noise": noise, "bit_depth": bit_depth,
                "specular": specular, "seed": seed},
    )


def write_scene(scene: SyntheticScene, folder) -> Path:
    """Write a scene in the DiLiGenT layout; the truth beyond normals goes to ``truth/``.

    ``folder`` gets the images, ``filenames.txt``, ``light_directions.txt``,
    ``light_intensities.txt``, ``mask.png`` and ``Normal_gt.mat``; ``folder/truth``
    gets ``albedo.npy``, ``roughness.npy``, ``height.npy`` and ``scene.json``.

    References
    ----------
    .. [1] The DiLiGenT folder layout of the README, section "Using it" (the ``STACK``
           table).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> from photostereo import synthetic
    >>> from photostereo.io import load_stack
    >>> scene = synthetic.render(synthetic.sphere((16, 16)), synthetic.ring_lights(6))
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     path = synthetic.write_scene(scene, Path(folder) / "sphere")
    ...     print(load_stack(path).num_lights, (path / "Normal_gt.mat").exists())
    6 True
    """
    from photostereo.io import write_diligent, write_json, write_npy

    folder = Path(folder)
    write_diligent(folder, scene.raw_images, scene.light_directions, scene.light_intensities,
                   scene.mask, np.nan_to_num(scene.normals))
    truth = folder / "truth"
    write_npy(truth / "albedo.npy", scene.albedo.astype(np.float32))
    write_npy(truth / "roughness.npy", scene.roughness.astype(np.float32))
    write_npy(truth / "height.npy", scene.height.astype(np.float32))
    write_json(truth / "scene.json", scene.params)
    return folder
