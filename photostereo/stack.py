"""The :class:`ImageStack`: one object for everything photometric stereo reads."""

from __future__ import annotations

from contextvars import ContextVar
from dataclasses import dataclass, field

import numpy as np

from photostereo.conventions import check_array, check_light_directions, check_type, to_grey
from photostereo.errors import PhotostereoError

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["FRAMES_CHECKED_FINITE", "ImageStack"]

FRAMES_CHECKED_FINITE: ContextVar[bool] = ContextVar("frames_checked_finite", default=False)
"""Set by a loader that checked each frame finite as it converted it (in parallel threads), so that
constructing the stack does not pass over every value once more."""


@dataclass(frozen=True)
class ImageStack:
    """Images of a still object under K known lights, in the camera frame.

    Attributes
    ----------
    images : (K, H, W, C) float32
        Linear radiance scaled to [0, 1] of full scale (raw / 65535 or raw / 255),
        with each light's per-channel intensity divided out. C is 1 or 3. Finite.
    light_directions : (K, 3) float64
        Unit vectors from the surface toward each light (length within
        :data:`~photostereo.conventions.UNIT_TOLERANCE` of 1, z > 0).
    light_intensities : (K, C) float64
        The per-light, per-channel intensities that were divided out of ``images``.
    mask : (H, W) bool
        The pixels to reconstruct.
    saturated : (K, H, W) bool
        Observations at the sensor's maximum in any channel (before division).
    dark : (K, H, W) bool
        Observations below the dark threshold (shadowed, or lost in noise).
    normals_gt : (H, W, 3) float32 or None
        Ground-truth normals where known.
    bit_depth : int
        8 or 16: the precision of the source images.
    source : dict
        Where each part came from (layout, paths), for the report.

    Build one from files with :func:`photostereo.io.load_stack`, or from arrays
    with :meth:`from_arrays`; constructed directly, every attribute is checked.

    References
    ----------
    .. [1] The camera frame and shapes of the README, section "Notation and conventions".
    .. [2] Shi, B., Wu, Z., Mo, Z., Duan, D., Yeung, S.-K., & Tan, P. (2016). A benchmark
           dataset and evaluation for non-Lambertian and uncalibrated photometric stereo.
           CVPR 2016, 3707-3716; extended in IEEE TPAMI 41(2), 2019.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.stack import ImageStack
    >>> raw = np.full((3, 4, 5), 128, np.uint8)
    >>> lights = [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, 0.6, 0.8]]
    >>> stack = ImageStack.from_arrays(raw, lights)
    >>> stack.num_lights, stack.shape, stack.bit_depth, round(float(stack.images.max()), 4)
    (3, (4, 5), 8, 0.502)
    """

    images: np.ndarray
    light_directions: np.ndarray
    light_intensities: np.ndarray
    mask: np.ndarray
    saturated: np.ndarray
    dark: np.ndarray
    normals_gt: np.ndarray | None = None
    bit_depth: int = 16
    source: dict = field(default_factory=dict)

    def __post_init__(self):
        dims: dict = {}
        check_array("images", self.images, ("K", "H", "W", "C"), dtype_kind="f",
                    finite=not FRAMES_CHECKED_FINITE.get(), dims=dims)
        check_array("light_directions", self.light_directions, ("K", 3), finite=True, dims=dims)
        check_array("light_intensities", self.light_intensities, ("K", "C"), finite=True, dims=dims)
        check_array("mask", self.mask, ("H", "W"), dtype_kind="b", dims=dims)
        check_array("saturated", self.saturated, ("K", "H", "W"), dtype_kind="b", dims=dims)
        check_array("dark", self.dark, ("K", "H", "W"), dtype_kind="b", dims=dims)
        if self.normals_gt is not None:
            check_array("normals_gt", self.normals_gt, ("H", "W", 3), dims=dims)
        if dims["C"] not in (1, 3):
            raise PhotostereoError(f"images: expected 1 or 3 channels, got {dims['C']}")
        check_light_directions("light_directions", self.light_directions)
        check_type("source", self.source, dict, "a dict")

    @classmethod
    def from_arrays(cls, images, lights, mask=None, intensities=None) -> "ImageStack":
        """A stack from raw images in memory, flagged as the file readers flag them.

        Parameters
        ----------
        images : (K, H, W) or (K, H, W, C) uint8, uint16 or float array_like
            Raw camera values, one image per light; C is 1 or 3 (RGB). Full scale is
            255 (uint8), 65535 (uint16) or 1.0 (float): an observation with a channel
            at full scale is saturated, one with every channel at or below 1/255 of
            it is dark (:func:`photostereo.io.raw_flags`).
        lights : (K, 3) float array_like
            Directions from the surface toward each light; normalised (with a
            warning) when not unit length; at least 3, well conditioned.
        mask : (H, W) bool array_like, optional
            The pixels to reconstruct; all pixels when absent.
        intensities : (K,), (K, 1) or (K, C) float array_like, optional
            Per-light (per-channel) intensities, divided out; ones when absent.

        Returns
        -------
        stack : ImageStack
            ``bit_depth`` 8, 16 or 32 (float), ``source["layout"] == "arrays"``.

        Raises
        ------
        PhotostereoError
            Naming the argument that is wrong (see :func:`photostereo.io.build_stack`).

        Examples
        --------
        >>> stack = ImageStack.from_arrays(raw, lights, mask=raw.max(axis=0) > 0)  # doctest: +SKIP
        """
        from photostereo.io import build_stack

        raw = np.asarray(images)
        if raw.ndim == 3:
            raw = raw[..., None]
        check_array("images", raw, ("K", "H", "W", "C"), dtype_kind="uif")
        return build_stack(list(raw), lights, intensities, mask,
                           names=[f"images[{i}]" for i in range(len(raw))],
                           source={"layout": "arrays", "light_directions": "lights",
                                   "light_intensities": "intensities"})

    def __repr__(self) -> str:
        k, (h, w), c = self.num_lights, self.shape, self.num_channels
        inside = self.mask.sum()
        saturated = int(self.saturated[:, self.mask].sum())
        dark = int(self.dark[:, self.mask].sum())
        total = max(int(inside) * k, 1)
        where = self.source.get("folder") or self.source.get("listing") or self.source.get("layout")
        return (f"ImageStack({k} lights, {w}x{h} px, {c} channel(s), {self.bit_depth}-bit, {inside} mask pixels,\n"
                f"  images {self.images.shape} {self.images.dtype}, saturated {saturated / total:.1%} and "
                f"dark {dark / total:.1%} of the mask's observations,\n"
                f"  ground truth {'yes' if self.normals_gt is not None else 'no'}"
                + (f", from {where!r})" if where else ")"))

    @property
    def num_lights(self) -> int:
        return self.images.shape[0]

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the images."""
        return self.images.shape[1:3]

    @property
    def num_channels(self) -> int:
        return self.images.shape[3]

    def grey(self, clip: bool = True) -> np.ndarray:
        """(K, H, W) float32 grey images by the BT.601 weights (see :func:`to_grey`)."""
        return to_grey(self.images, clip=clip)

    def valid_observations(self) -> np.ndarray:
        """(K, H, W) bool: observations neither dark nor saturated."""
        return ~(self.dark | self.saturated)

    def with_lights(self, light_directions, light_intensities=None) -> "ImageStack":
        """A copy with other lights (e.g. from a calibration).

        The images are re-scaled so that the new intensities, not the old ones, are
        divided out. The lights are checked as the loaders check a lights file's.

        Parameters
        ----------
        light_directions : (K, 3) float array_like
            Unit vectors toward the lights, at least 3, well conditioned
            (:func:`photostereo.io.check_light_set`).
        light_intensities : (K,), (K, 1) or (K, C) float array_like, optional
            Positive; the stack's own when absent (:func:`photostereo.io.expand_intensities`).

        Returns
        -------
        stack : ImageStack
        """
        from photostereo.io import check_light_set, expand_intensities  # io imports this module

        dirs = np.asarray(light_directions, dtype=np.float64)
        check_array("light_directions", dirs, (self.num_lights, 3), finite=True)
        check_light_directions("light_directions", dirs)
        # As the loaders check a lights file: a nearly coplanar set was taken.
        check_light_set(dirs, "light_directions")
        images = self.images
        intensities = self.light_intensities
        if light_intensities is not None:
            new = expand_intensities(light_intensities, self.num_lights, self.num_channels, "light_intensities")
            scale = (intensities / new).astype(np.float32)
            images = images * scale[:, None, None, :]
            intensities = new
        return ImageStack(
            images=images, light_directions=dirs, light_intensities=intensities,
            mask=self.mask, saturated=self.saturated, dark=self.dark,
            normals_gt=self.normals_gt, bit_depth=self.bit_depth, source=dict(self.source),
        )
