"""Compiled (numba) conversion of one decoded image into its frame of a stack.

:func:`photostereo.io.convert_raw` (with the mask gather of
``_StackAssembly._fill``) is the reference; tests check that these give the same
bits. One pass over the raw image, a row at a time while it is in cache, instead
of eight NumPy passes over the frame, and without the GIL, so that conversion
overlaps with decoding in the other threads. ``error_model="numpy"``: without
numba's check for a zero divisor the divisions are vectorised (0.3 ms a 612x512 RGB
frame, not 2), with IEEE quotients as NumPy's.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["convert_frame", "flag_frame"]


@njit(nogil=True, cache=True)
def _flag_row(raw_row, mask_row, saturated_row, dark_row, usable, used, saturated_at, dark_at, counts, peak):
    """Flags of one row (W, C) into ``saturated_row`` and ``dark_row`` (W,) bool, and of its
    mask pixels into ``usable`` from index ``used``, raising ``peak[0]`` to the row's largest
    value; returns the next index."""
    width, channels = raw_row.shape
    largest = peak[0]
    if channels == 3:  # spelled out: the whole pass over a 612x512 ball frame takes 0.8 ms, not 1.2 to 1.9
        for x in range(width):
            brightest = max(raw_row[x, 0], max(raw_row[x, 1], raw_row[x, 2]))
            saturated_row[x], dark_row[x] = brightest >= saturated_at, brightest <= dark_at
            largest = max(largest, brightest)
    else:
        for x in range(width):
            brightest = raw_row[x, 0]
            for c in range(1, channels):
                brightest = max(brightest, raw_row[x, c])
            saturated_row[x], dark_row[x] = brightest >= saturated_at, brightest <= dark_at
            largest = max(largest, brightest)
    peak[0] = largest
    for x in range(width):
        if mask_row[x]:
            usable[used] = not (saturated_row[x] or dark_row[x])
            counts[0] += dark_row[x]
            counts[1] += saturated_row[x]
            used += 1
    return used


@njit(nogil=True, cache=True, error_model="numpy")
def convert_frame(raw, table, scale, clip, divisor, saturated_at, dark_at, mask, frame, saturated, dark, usable, peak):
    """``frame = max(raw / scale, 0 if clip) / divisor``, or ``table[raw] / divisor``, in
    float32, with the flags.

    Parameters
    ----------
    raw : (H, W, C) uint8, uint16 or float32, C-contiguous
    table : (N,) float32 or None
        Each integer raw value's value (e.g. sRGB-linearised, N = 256), in place of ``raw / scale``.
        Numba prunes the branch not taken (``is None`` of an argument), so float ``raw`` compiles.
    scale : float32
        Full scale.
    clip : bool
        Clip at 0 (float images).
    divisor : (W * C,) float32
        The intensities of one frame, tiled along a row.
    saturated_at, dark_at : scalar of raw's dtype
        Any channel at or above ``saturated_at`` is saturated (NaN: none); all at or
        below ``dark_at``, dark.
    mask : (H, W) bool
    frame : (H, W, C) float32, C-contiguous
        Written.
    saturated, dark : (H, W) bool
        Written.
    usable : (P,) bool
        Written: neither flag, for the P mask pixels in row-major order.
    peak : (1,) of raw's dtype
        Raised to the frame's largest value (:func:`photostereo.io.white_level` is decided
        on the stack's); start it at 0.

    Returns
    -------
    counts : (2,) int64
        Dark and saturated pixels inside the mask.
    """
    height, width, channels = raw.shape
    rows, values = raw.reshape(height, width * channels), frame.reshape(height, width * channels)
    counts = np.zeros(2, dtype=np.int64)
    used = 0
    for y in range(height):
        row, out = rows[y], values[y]
        if table is not None:
            for i in range(row.size):
                out[i] = table[row[i]] / divisor[i]
        elif clip:
            for i in range(row.size):
                value = np.float32(row[i]) / scale
                out[i] = (np.float32(0.0) if value <= 0.0 else value) / divisor[i]  # np.maximum's: -0 is +0, NaN kept
        else:
            for i in range(row.size):
                out[i] = np.float32(row[i]) / scale / divisor[i]
        used = _flag_row(raw[y], mask[y], saturated[y], dark[y], usable, used, saturated_at, dark_at, counts, peak)
    return counts


@njit(nogil=True, cache=True)
def flag_frame(raw, saturated_at, dark_at, mask, saturated, dark, usable, peak):
    """:func:`convert_frame`'s flags and peak alone, for images kept raw (the banded loader's cache).

    Parameters
    ----------
    raw : (H, W, C) uint8, uint16 or float32, C-contiguous
    saturated_at, dark_at, mask, saturated, dark, usable, peak :
        As :func:`convert_frame`.

    Returns
    -------
    counts : (2,) int64
        Dark and saturated pixels inside the mask.
    """
    counts = np.zeros(2, dtype=np.int64)
    used = 0
    for y in range(raw.shape[0]):
        used = _flag_row(raw[y], mask[y], saturated[y], dark[y], usable, used, saturated_at, dark_at, counts, peak)
    return counts
