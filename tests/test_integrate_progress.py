"""Progress callbacks of the integrators: ``integrate(..., progress=cb)`` reports and ends at its total."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from photostereo.conventions import gradients_to_normals
from photostereo.errors import PhotostereoError
from photostereo.integrate import METHODS, integrate

sys.path.insert(0, str(Path(__file__).resolve().parent))
from integrate_helpers import grid_xy, sphere_in_front_of_a_camera  # noqa: E402


def bumpy_cap(h=48, w=56):
    """Normals and mask of a bumpy spherical cap: enough unknowns for several CG iterations."""
    x, y = grid_xy(h, w)
    X, Y = x - (w - 1) / 2, y - (h - 1) / 2
    mask = X**2 + Y**2 < 20.0**2
    z = np.sqrt(np.maximum(30.0**2 - X**2 - Y**2, 1.0))
    p = -X / z + 0.2 * np.cos(X / 3.0)
    q = -Y / z + 0.2 * np.sin(Y / 4.0)
    return gradients_to_normals(p, q), mask


class Recorder:
    def __init__(self):
        self.calls = []

    def __call__(self, done, total):
        self.calls.append((done, total))


def check_calls(calls):
    """Every call has the same total, ``done`` never goes back, never passes it, and ends at it."""
    assert calls, "progress was never called"
    totals = {total for _, total in calls}
    assert len(totals) == 1
    total = totals.pop()
    done = [d for d, _ in calls]
    assert all(0 <= d <= total for d in done)
    assert done == sorted(done)
    assert done[-1] == total
    return total


@pytest.mark.parametrize("method", METHODS)
def test_every_method_reports_up_to_its_total(method):
    normals, mask = bumpy_cap()
    recorder = Recorder()
    integrate(normals, mask, method, progress=recorder)
    total = check_calls(recorder.calls)
    if method in ("lsq", "bilateral"):  # iterative: reports on the way, not only at the end
        assert len(recorder.calls) >= 3 and recorder.calls[0][0] < total


@pytest.mark.parametrize("weighted", [False, True])
def test_lsq_with_progress_has_the_same_iterates(weighted):
    """The compiled solve (weights: PairwiseLaplacian) reports between chunks of
    iterations that carry the whole CG state: the height is the same bit for bit."""
    normals, mask = bumpy_cap()
    weights = np.where(mask, 0.2 + np.abs(normals[..., 0]), 0.0) if weighted else None
    options = {} if weights is None else {"weights": weights}
    quiet, quiet_result = integrate(normals, mask, "lsq", **options)
    recorder = Recorder()
    reported, result = integrate(normals, mask, "lsq", progress=recorder, **options)
    np.testing.assert_array_equal(reported, quiet)
    assert result.iterations == quiet_result.iterations > 4
    check_calls(recorder.calls)
    assert len(recorder.calls) >= 2


def test_bilateral_reports_each_step_against_the_step_limit():
    normals, mask = bumpy_cap()
    recorder = Recorder()
    _, result = integrate(normals, mask, "bilateral", progress=recorder, max_iter=40)
    assert check_calls(recorder.calls) == 40 + 2
    # The first solve, each reweighting step, and the last solve.
    assert len(recorder.calls) == result.iterations + 2
    assert [d for d, _ in recorder.calls[:-1]] == list(range(1, result.iterations + 2))


@pytest.mark.parametrize("method", ["lsq", "bilateral"])
def test_perspective_integrators_report_too(method):
    K, _, normals, mask, _ = sphere_in_front_of_a_camera(48, 64, f=80.0)
    recorder = Recorder()
    integrate(normals, mask, method, K=K, progress=recorder)
    check_calls(recorder.calls)
    assert len(recorder.calls) >= 2


def test_progress_must_be_callable():
    normals, mask = bumpy_cap()
    with pytest.raises(PhotostereoError, match=r"^progress: expected a callable progress\(done, total\)"):
        integrate(normals, mask, "lsq", progress=5)
