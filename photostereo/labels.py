"""Placing a text label beside its marker where no other label or marker is (pure geometry).

Used by the figures (:mod:`photostereo.figures`) and by ``calibration.png``; boxes
are ``(left, top, right, bottom)`` in any one unit.
"""

from __future__ import annotations

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["overlap_area", "least_overlapping"]


def overlap_area(box, boxes) -> float:
    """Total area by which ``box`` overlaps the ``boxes``.

    References
    ----------
    .. [1] The least-overlap placement of labels beside their markers (the figures and
           calibration.png).

    Examples
    --------
    >>> from photostereo.labels import overlap_area
    >>> overlap_area((0, 0, 2, 2), [(1, 1, 3, 3), (5, 5, 6, 6)])
    1
    """
    return sum(max(0, min(box[2], t[2]) - max(box[0], t[0])) * max(0, min(box[3], t[3]) - max(box[1], t[1]))
               for t in boxes)


def least_overlapping(candidates, taken) -> int:
    """Index of the first candidate box that overlaps none of ``taken``, else of the
    first one with the least overlap.

    References
    ----------
    .. [1] The least-overlap placement of labels beside their markers (the figures and
           calibration.png).

    Examples
    --------
    >>> from photostereo.labels import least_overlapping
    >>> least_overlapping([(0, 0, 2, 2), (3, 0, 5, 2)], [(1, 1, 3, 3)])
    1
    """
    best, best_area = 0, None
    for i, box in enumerate(candidates):
        area = overlap_area(box, taken)
        if area == 0:
            return i
        if best_area is None or area < best_area:
            best, best_area = i, area
    return best
