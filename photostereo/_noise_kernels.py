"""Compiled (numba) passes of the noise model's estimate (:func:`photostereo.noise.estimate_noise`).

The NumPy code of :mod:`photostereo.noise` is their reference (tests check that they
agree exactly): the residuals and their second differences in one pass each,
without (K, P) temporaries, and the equal-count bins' medians without sorting the
millions of differences (a radix select finds the bin edges).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from photostereo.conventions import MAD_TO_SD

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["residuals", "second_differences", "bin_statistics"]

_BLOCK = 256
"""Pixels per parallel block: each light's row of a block is contiguous."""

_RADIX_BITS = 20
"""Leading bits of a level's float64 pattern that pick its histogram bucket (1M buckets)."""


@njit(cache=True, parallel=True)
def residuals(y, used, lights, normals, albedo, residual):
    """Fill ``residual`` (K, P) float64 with each lit, used observation's Neyman-Scott scaled
    residual ``(y - albedo n . l) sqrt(n / (n - 3))`` (NaN elsewhere, and where a pixel has 3
    or fewer); ``normals`` (P, 3), ``albedo`` (P,) float64 (NaN where the fit failed)."""
    num_lights, num_pixels = y.shape
    for block in prange((num_pixels + _BLOCK - 1) // _BLOCK):
        first, stop = block * _BLOCK, min(num_pixels, (block + 1) * _BLOCK)
        counts = np.zeros(stop - first, dtype=np.int64)
        for k in range(num_lights):
            lx, ly, lz = lights[k, 0], lights[k, 1], lights[k, 2]
            for p in range(first, stop):
                predicted = albedo[p] * (lx * normals[p, 0] + ly * normals[p, 1] + lz * normals[p, 2])
                value = y[k, p]
                if used[k, p] and predicted > 0.0 and math.isfinite(value):  # NaN fits predict NaN
                    counts[p - first] += 1
                    residual[k, p] = value - predicted
                else:
                    residual[k, p] = np.nan
        inflate = np.empty(stop - first)
        for i in range(stop - first):
            count = counts[i]
            inflate[i] = math.sqrt(count / max(count - 3, 1)) if count > 3 else np.nan
        for k in range(num_lights):
            for p in range(first, stop):
                residual[k, p] = residual[k, p] * inflate[p - first]


def work_array(work, name, size, dtype=np.float64):
    """A (size,) array of ``dtype``: fresh when ``work`` is None, else the start of the one
    ``work`` (a dict kept from one estimate to the next) holds under ``name``, grown when too
    small. The second estimate of :func:`photostereo.estimate.lambertian.observation_noise`
    thus writes over the first one's 57 MB (on the DiLiGenT cat; the residuals themselves come
    from :mod:`photostereo.scratch`) instead of new memory, which the system zeroes first
    (4.7 ms per 62 MB).

    Returns
    -------
    array : (size,) dtype, C-contiguous
    """
    if work is None:
        return np.empty(size, dtype=dtype)
    held = work.get(name)
    if held is None or held.size < size or held.dtype != dtype:
        held = work[name] = np.empty(size, dtype=dtype)
    return held[:size]


def second_differences(residual, lights, normals, albedo, left, middle, right, work=None):
    """``r[left] - 2 r[middle] + r[right]`` of each light's residuals where finite, with the
    middle pixel's predicted level, in NumPy's order (light-major, then run); the arrays from
    ``work`` (:func:`work_array`) when given.

    Returns
    -------
    level, difference : (N,) float64
    """
    counts = _finite_differences(residual, left, middle, right)
    offsets = np.zeros(counts.size + 1, dtype=np.int64)
    offsets[1:] = np.cumsum(counts)
    # allocated by NumPy, which asks for huge pages: the kernel's own allocation of these
    # 125 MB (on cat) took twice as long as filling them
    level, difference = work_array(work, "level", offsets[-1]), work_array(work, "difference", offsets[-1])
    _fill_differences(residual, lights, normals, albedo, left, middle, right, offsets, level, difference)
    return level, difference


@njit(cache=True, parallel=True)
def _finite_differences(residual, left, middle, right):
    """(K,) int64: how many of each light's second differences are finite."""
    num_lights, num_runs = residual.shape[0], middle.size
    counts = np.zeros(num_lights, dtype=np.int64)
    for k in prange(num_lights):
        found = 0
        for r in range(num_runs):
            if math.isfinite(residual[k, left[r]] - 2.0 * residual[k, middle[r]] + residual[k, right[r]]):
                found += 1
        counts[k] = found
    return counts


@njit(cache=True, parallel=True)
def _fill_differences(residual, lights, normals, albedo, left, middle, right, offsets, level, difference):
    """Write light k's finite second differences and their levels from ``offsets[k]`` on."""
    for k in prange(residual.shape[0]):
        lx, ly, lz = lights[k, 0], lights[k, 1], lights[k, 2]
        at = offsets[k]
        for r in range(middle.size):
            m = middle[r]
            d = residual[k, left[r]] - 2.0 * residual[k, m] + residual[k, right[r]]
            if math.isfinite(d):
                difference[at] = d
                level[at] = albedo[m] * (lx * normals[m, 0] + ly * normals[m, 1] + lz * normals[m, 2])
                at += 1


def order_statistics(level, ranks, work=None):
    """:func:`_order_statistics` with its three (2 ** _RADIX_BITS,) tables from ``work``
    (:func:`work_array`; fresh when None), allocated by NumPy: numba's own allocation of
    them, page by page, cost more than the rest of the pass (26 against 9 ms on the DiLiGenT
    cat's 1.6 million levels). They count levels, so int32 holds them below 2^31 levels: 12
    MB instead of 24, which fresh from the system cost 7.0 against 13.2 ms on the cat.

    Returns
    -------
    values : (R,) float64
    below : (R,) int64
    """
    size = 1 << _RADIX_BITS
    dtype = np.int32 if level.size < np.iinfo(np.int32).max else np.int64
    tables = [work_array(work, name, size, dtype) for name in ("histogram", "end", "slot")]
    return _order_statistics(level, ranks, *tables)


@njit(cache=True)
def _order_statistics(level, ranks, histogram, end, slot):
    """The ``ranks``-th smallest of the positive ``level`` ((R,) ascending int64 ranks) and how
    many levels lie below each, by a histogram of the leading bits of their float64 patterns
    (in the order of the values, for positive floats), then a selection in the ranks' buckets
    alone (several times cheaper than sorting their ~10,000 members each), or a sort of a
    bucket that holds several ranks; ``histogram``, ``end`` and ``slot`` ((2 ** _RADIX_BITS,)
    int32, or int64 from 2^31 levels on) are work space, overwritten.

    Returns
    -------
    values : (R,) float64
    below : (R,) int64
        Levels smaller than each value.
    """
    shift = np.uint64(64 - _RADIX_BITS)
    keys = level.view(np.uint64)
    histogram[:] = 0
    for key in keys:
        histogram[key >> shift] += 1
    total = 0
    for b in range(histogram.size):
        total += histogram[b]
        end[b] = total
    bucket = np.searchsorted(end, ranks, side="right")
    slot[:] = -1  # each rank's bucket's place in ``members``
    # a bit per bucket, whether it is a rank's: 128 KB stay in cache, the 8 MB of slots do not
    wanted = np.zeros(histogram.size >> 6, dtype=np.uint64)
    six, low_bits, one = np.uint64(6), np.uint64(63), np.uint64(1)
    offsets = np.zeros(ranks.size + 1, dtype=np.int64)
    count = 0
    for e in range(ranks.size):
        if slot[bucket[e]] < 0:
            slot[bucket[e]] = count
            offsets[count + 1] = offsets[count] + histogram[bucket[e]]
            count += 1
            b = np.uint64(bucket[e])
            wanted[b >> six] |= one << (b & low_bits)
    members = np.empty(offsets[count])
    filled = offsets[:count].copy()
    for i in range(keys.size):
        b = keys[i] >> shift
        if (wanted[b >> six] >> (b & low_bits)) & one:
            s = slot[b]
            members[filled[s]] = level[i]
            filled[s] += 1
    # A bucket that holds several ranks is sorted once: a flat stretch of a render puts 100,000
    # equal levels in one bucket, and a selection for each of its ranks cost several times more.
    shared = np.zeros(count, dtype=np.int64)
    for e in range(ranks.size):
        shared[slot[bucket[e]]] += 1
    for s in range(count):
        if shared[s] > 1:
            members[offsets[s]:offsets[s + 1]].sort()
    values = np.empty(ranks.size)
    below = np.empty(ranks.size, dtype=np.int64)
    for e in range(ranks.size):
        s, first = slot[bucket[e]], end[bucket[e]] - histogram[bucket[e]]
        in_bucket = members[offsets[s]:offsets[s + 1]]
        if shared[s] > 1:
            value = in_bucket[ranks[e] - first]
            smaller = np.searchsorted(in_bucket, value, side="left")
        else:
            value = _select_pair(in_bucket, ranks[e] - first, ranks[e] - first)[0]
            smaller = 0
            for x in in_bucket:
                smaller += x < value
        values[e], below[e] = value, first + smaller
    return values, below


_CHUNKS = 64
"""Chunks of the elements that the binning passes run over in parallel (in order within each)."""

_TIES = 16
"""Levels tied with an edge value that a chunk keeps the place of (on cat: 30 in 19 chunks), so
that their pass visits them alone, not every element of their chunks."""


@njit(cache=True, parallel=True)
def _group_by_bin(level, difference, edges, values, below, bins, table, grouped):
    """Write to ``grouped`` (N,) float64 the differences grouped by their level's equal-count bin
    of ``edges`` (bin 0's, then bin 1's ...; within a bin in no particular order), the bins
    taken in the order of ``(level, position)``, a stable sort's, without sorting; ``values``
    and ``below`` are the levels at the inner edges and the counts of levels below them;
    ``bins`` (N,) uint16 (up to 65536 bins) and ``table`` (2 ** _RADIX_BITS,) int32 are work
    space."""
    inner, n = values.size, level.size
    size = (n + _CHUNKS - 1) // _CHUNKS
    # A positive level's leading bits (its _order_statistics bucket) give its bin, unless an
    # edge value shares them (-1): a look-up is 3x cheaper than comparing with every edge.
    shift = np.uint64(64 - _RADIX_BITS)
    keys, edge_buckets = level.view(np.uint64), (values.view(np.uint64) >> shift).astype(np.int64)
    e = 0
    for b in range(table.size):
        while e < inner and edge_buckets[e] < b:
            e += 1
        table[b] = -1 if e < inner and edge_buckets[e] == b else e
    counts = np.zeros((_CHUNKS, inner + 1), dtype=np.int64)
    tied = np.zeros(_CHUNKS, dtype=np.int64)
    found = np.empty((_CHUNKS, _TIES), dtype=np.int64)  # the first ties of each chunk, in order
    for c in prange(_CHUNKS):
        for i in range(c * size, min(n, (c + 1) * size)):
            low = np.int64(table[keys[i] >> shift])
            if low < 0:  # edge values below x, counted without branches (a bisection mispredicts)
                x, low = level[i], 0
                for e in range(inner):
                    low += values[e] < x
                if low < inner and values[low] == x:  # ties share their bucket with the edge
                    if tied[c] < _TIES:
                        found[c, tied[c]] = i
                    tied[c] += 1
            bins[i] = low
            counts[c, low] += 1
    met = np.zeros(inner, dtype=np.int64)  # ties with each edge value met so far, in order
    for c in range(_CHUNKS):
        positions = found[c, :tied[c]]
        if tied[c] > _TIES:  # more than were kept: find them again
            positions = np.empty(tied[c], dtype=np.int64)
            at = 0
            for i in range(c * size, min(n, (c + 1) * size)):
                if bins[i] < inner and values[bins[i]] == level[i]:
                    positions[at] = i
                    at += 1
        for i in positions:  # its position among the ties decides
            e = bins[i]
            moved = np.searchsorted(edges, below[e] + met[e], side="right") - 1
            met[e] += 1
            counts[c, e] -= 1
            counts[c, moved] += 1
            bins[i] = moved
    starts = np.empty((_CHUNKS, inner + 1), dtype=np.int64)  # each chunk's place in each bin
    for b in range(inner + 1):
        at = edges[b]
        for c in range(_CHUNKS):
            starts[c, b] = at
            at += counts[c, b]
    for c in prange(_CHUNKS):
        filled = starts[c].copy()
        for i in range(c * size, min(n, (c + 1) * size)):
            grouped[filled[bins[i]]] = difference[i]
            filled[bins[i]] += 1


@njit(cache=True, inline="always")
def _digit(bits, shift):
    """The 16-bit digit at ``shift`` of the key in the order of the float64 whose pattern is
    ``bits`` (not NaN): the sign bit set on the non-negative, every bit flipped on the negative."""
    key = ~bits if bits >> np.uint64(63) else bits | (np.uint64(1) << np.uint64(63))
    return (key >> shift) & np.uint64(0xFFFF)


@njit(cache=True)
def _select_pair(values, low_rank, high_rank):
    """The ``low_rank``-th and ``high_rank``-th smallest (``low_rank <= high_rank``) of the float64
    ``values`` (no NaN), by histograms of their keys' 16-bit digits from the leading one, each
    over the candidates the one before left, then a sort of the few left."""
    candidates = np.ascontiguousarray(values).view(np.uint64)
    shift = np.uint64(48)
    while candidates.size > 1024:
        histogram = np.zeros(1 << 16, dtype=np.int64)
        for bits in candidates:
            histogram[_digit(bits, shift)] += 1
        end = np.cumsum(histogram)
        low = np.searchsorted(end, low_rank, side="right")
        high = np.searchsorted(end, high_rank, side="right")
        first = end[low] - histogram[low]  # the ranks below the candidates kept
        chosen = np.empty(end[high] - first, dtype=np.uint64)
        at = 0
        low_digit, span = np.uint64(low), np.uint64(high - low)
        for bits in candidates:
            # one unsigned comparison (below low wraps above span): two made this loop 3x slower
            if _digit(bits, shift) - low_digit <= span:
                chosen[at] = bits
                at += 1
        candidates, low_rank, high_rank = chosen, low_rank - first, high_rank - first
        if shift == 0:
            break
        shift -= np.uint64(16)
    ordered = np.sort(candidates.view(np.float64))
    return ordered[low_rank], ordered[high_rank]


@njit(cache=True)
def _median(values):
    """``np.median`` of the float64 ``values`` (no NaN)."""
    low, high = _select_pair(values, (values.size - 1) // 2, values.size // 2)
    return (low + high) / 2.0


def bin_statistics(level, difference, edges, work=None):
    """The median level and the robust spread (1.4826 x median absolute deviation) of the
    differences in each equal-count bin of ``edges`` ((B + 1,) int64 ranks, 0 .. N), the bins
    taken in the order of ``(level, position)``.

    Parameters
    ----------
    level, difference : (N,) float64
        The levels positive.
    edges : (B + 1,) int64
    work : dict, optional
        Where the work arrays come from (:func:`work_array`); fresh ones when None.

    Returns
    -------
    centres, spreads : (B,) float64
    """
    num_bins = edges.size - 1
    # a bin's median level is the mean of two order statistics of all the levels
    sizes = edges[1:] - edges[:-1]
    middle = np.concatenate((edges[:-1] + (sizes - 1) // 2, edges[:-1] + sizes // 2))
    ranks = np.unique(np.concatenate((edges[1:-1], middle)))
    values, below = order_statistics(level, ranks, work)
    centres = (values[np.searchsorted(ranks, middle[:num_bins])]
               + values[np.searchsorted(ranks, middle[num_bins:])]) / 2.0
    # the work arrays allocated by NumPy, which asks for huge pages (see second_differences)
    grouped = work_array(work, "grouped", level.size)
    if num_bins == 1:
        grouped[:] = difference
    else:
        at_edges = np.searchsorted(ranks, edges[1:-1])
        bins = work_array(work, "bins", level.size, np.uint16)
        table = work_array(work, "table", 1 << _RADIX_BITS, np.int32)
        _group_by_bin(level, difference, edges, values[at_edges], below[at_edges], bins, table, grouped)
    return centres, _spreads(grouped, edges)


@njit(cache=True, parallel=True)
def _spreads(grouped, edges):
    """(B,) float64: 1.4826 x the median absolute deviation of each bin of ``grouped`` (N,)
    float64, which it overwrites with the deviations (fresh memory costs more than the pass)."""
    num_bins = edges.size - 1
    spreads = np.empty(num_bins)
    for b in prange(num_bins):
        values_b = grouped[edges[b]:edges[b + 1]]
        median = _median(values_b)
        for i in range(values_b.size):
            values_b[i] = abs(values_b[i] - median)
        spreads[b] = MAD_TO_SD * _median(values_b)
    return spreads
