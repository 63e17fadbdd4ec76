"""Scratch memory that one estimate's stages hand on to each other.

A fresh array of tens of megabytes costs more than the pass that fills it: the system
zeroes every page before the first write (a fresh 35 MB (P, K) float64 array took 28
against 12 ms to fill on the DiLiGenT cat, reused). Within :func:`scratch_scope` (which
:func:`photostereo.estimate.estimate_normals` opens around its work), :func:`scratch_array`
hands out the same memory again under a name once nothing made from it is alive: the noise
model's residuals, then the rough fit's pixel-major observations. Outside a scope, and
whenever an earlier array from the buffer is still referenced, it is a fresh ``np.empty``.
"""

from __future__ import annotations

import contextlib
import contextvars
import sys
import threading

import numpy as np

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["OBSERVATIONS", "scratch_scope", "scratch_array"]

OBSERVATIONS = "observations, float64"
"""The buffer of one float64 value per observation ((K, P) or (N, K)): the noise model's
residuals (:func:`photostereo.noise.estimate_noise`), then the rough fit's pixel-major
observations (:func:`photostereo.estimate.oren_nayar.fit_oren_nayar`)."""

_POOL: contextvars.ContextVar = contextvars.ContextVar("photostereo_scratch", default=None)

_OWNER = "thread"
"""The pool's entry that names the thread that opened the scope: a context copied into other
threads (``contextvars.copy_context``) would otherwise hand them one buffer at once."""

_UNREFERENCED = 3
"""``sys.getrefcount`` of a buffer that only the pool holds: the pool's dict, the local name
and the call's argument. A live view or reshape of it holds one more (NumPy views keep
their base)."""


@contextlib.contextmanager
def scratch_scope():
    """Let :func:`scratch_array` reuse its buffers until the scope ends (nested scopes share
    the outermost one's); the buffers are released with it.

    References
    ----------
    .. [1] Python's ``contextvars``: each thread (and task) sees its own scope.

    Examples
    --------
    >>> from photostereo.scratch import scratch_array, scratch_scope
    >>> with scratch_scope():
    ...     first = scratch_array("demo", 1000)
    ...     address = first.ctypes.data
    ...     del first  # nothing made from the buffer is alive: the next request reuses it
    ...     scratch_array("demo", 500).ctypes.data == address
    True
    """
    if _POOL.get() is not None:
        yield
        return
    token = _POOL.set({_OWNER: threading.get_ident()})
    try:
        yield
    finally:
        _POOL.reset(token)


def scratch_array(name: str, size: int, dtype=np.float64) -> np.ndarray:
    """A (size,) ``dtype`` array, C-contiguous, of unspecified values: the start of the scope's
    buffer ``name`` when one is open and no array made from that buffer is still alive (it is
    grown when too small), else fresh.

    Parameters
    ----------
    name : str
        Buffers of one name are handed out one at a time; the callers of one name must not
        need the values a previous caller left.
    size : int
    dtype : numpy dtype

    Returns
    -------
    array : (size,) dtype

    References
    ----------
    .. [1] The module docstring: why fresh memory costs more than reused.

    Examples
    --------
    >>> from photostereo.scratch import scratch_array, scratch_scope
    >>> with scratch_scope():
    ...     held = scratch_array("demo", 10)
    ...     other = scratch_array("demo", 10)  # the first is still alive: fresh memory
    >>> bool(np.shares_memory(held, other))
    False
    """
    pool = _POOL.get()
    if pool is None or pool[_OWNER] != threading.get_ident():  # a scope's buffers serve its own thread
        return np.empty(size, dtype=dtype)
    held = pool.get(name)
    if held is not None and sys.getrefcount(held) > _UNREFERENCED:
        return np.empty(size, dtype=dtype)  # still in use: leave it to its user
    if held is None or held.size < size or held.dtype != dtype:
        held = pool[name] = np.empty(size, dtype=dtype)
    return held[:size]
