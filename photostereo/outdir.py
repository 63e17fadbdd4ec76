"""Output folders that never lose data: written aside, moved into place in one step.

A run writes into a temporary folder ``.NAME.PID-XXXXXXXX.part`` beside OUTDIR
(PID: the writing process) and renames it onto OUTDIR when complete. The rename
is the check: onto a missing or empty OUTDIR it succeeds, onto anything else the
kernel refuses it, so a folder that appears at OUTDIR during the run survives and
of two runs on one OUTDIR only one succeeds. ``force`` replaces only the folder
that was at OUTDIR when the run started, by one atomic exchange where the system
has one (Linux ``renameat2``), else by two renames with the interrupting signals
held between them. An OUTDIR that is, or holds, what the run reads (or the
working directory, the home folder, ``/``) is refused. A symbolic link at OUTDIR
is followed: the results go where it points, and the link stays.

Folders left beside OUTDIR by a process that died (``kill -9``, power loss) are
recognised by the PID in their name: the next run on that OUTDIR removes them, or
puts back the previous contents that a killed ``force`` had moved aside, and says
so in a :class:`~photostereo.errors.PhotostereoWarning`; the same holds for the
banded image caches (:func:`cache_folder`) in a folder of the user's choosing.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import re
import shutil
import signal
import socket
import sys
import tempfile
import threading
import warnings
from pathlib import Path

from photostereo.errors import PhotostereoError, PhotostereoWarning

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["current_umask", "check_output_folder", "cache_folder", "atomic_directory"]


PART, OLD = ".part", ".old"
"""Suffixes of a run's new contents and of the previous contents it moved aside."""

HELD_SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name))

_active: set[Path] = set()
"""Temporary folders of this process's runs in progress (never leftovers, whatever their PID)."""


def current_umask() -> int:
    """The process's file-creation mask (read without changing it for longer than a call).

    References
    ----------
    .. [1] The output-folder rules of the README, section "What OUTDIR holds" (temporary
           folder, one atomic move; Linux renameat2(2) for the exchange).

    Examples
    --------
    >>> import os
    >>> from photostereo.outdir import current_umask
    >>> previous = os.umask(0o022)
    >>> oct(current_umask()), oct(os.umask(previous))
    ('0o22', '0o22')
    """
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _label(target: Path, real: Path) -> str:
    """OUTDIR as given, and where it leads when it is a link."""
    return f"{target} (a link to {real})" if os.path.islink(target) else str(target)


def resolve_output(target) -> Path:
    """OUTDIR as an absolute path with symbolic links followed; refuses a link loop."""
    real = Path(os.path.realpath(target))
    if real.is_symlink():
        raise PhotostereoError(f"{target}: output folder is a symbolic link that cannot be followed (a loop)")
    return real


def check_output_folder(target, force: bool = False, reads=()) -> Path:
    """Refuse an OUTDIR that this run may not write; return it resolved.

    Parameters
    ----------
    target : str or Path
        OUTDIR as given (a symbolic link is followed).
    force : bool
        A non-empty OUTDIR may be replaced.
    reads : iterable of str or Path or None
        Every file and folder the run reads; OUTDIR may neither be nor contain one
        (``None`` entries are skipped).

    Returns
    -------
    real : Path
        OUTDIR, absolute, links followed.

    References
    ----------
    .. [1] The output-folder rules of the README, section "What OUTDIR holds" (temporary
           folder, one atomic move; Linux renameat2(2) for the exchange).

    Examples
    --------
    >>> import os
    >>> import tempfile
    >>> from pathlib import Path
    >>> from photostereo.errors import PhotostereoError
    >>> from photostereo.outdir import check_output_folder
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     print(check_output_folder(Path(folder) / "new").name)
    ...     try:
    ...         check_output_folder(folder, reads=[folder])  # an OUTDIR that holds an input is refused
    ...     except PhotostereoError as error:
    ...         print(type(error).__name__)
    new
    PhotostereoError
    """
    target = Path(target)
    real = resolve_output(target)
    label = _label(target, real)
    if real == Path(real.anchor):
        raise PhotostereoError(f"{label}: output folder is the root folder; choose another OUTDIR")
    places = [(Path(os.path.realpath(p)), f"the input {p}, which this run reads") for p in reads if p is not None]
    places.append((Path.cwd().resolve(), "the working directory"))
    with contextlib.suppress(RuntimeError, KeyError):  # no home folder known
        places.append((Path.home().resolve(), "the home folder"))
    for place, words in places:
        if place == real or real in place.parents:
            raise PhotostereoError(f"{label}: output folder {'is' if place == real else 'contains'} {words}; "
                                   "choose another OUTDIR")
    if real.exists() and not real.is_dir():
        raise PhotostereoError(f"{label}: exists and is not a folder")
    blocking = next((p for p in real.parents if p.exists()), None)
    if blocking is not None and not blocking.is_dir():
        raise PhotostereoError(f"{label}: cannot write output folder ({blocking} is not a folder)")
    if not force and _holds_something(real):
        raise _not_empty(label)
    return real


def _not_empty(label: str) -> PhotostereoError:
    return PhotostereoError(f"{label}: output folder is not empty (use --force to replace it)")


def _holds_something(folder: Path) -> bool:
    """Whether ``folder`` is a folder with at least one entry."""
    try:
        with os.scandir(folder) as entries:
            return next(entries, None) is not None
    except (FileNotFoundError, NotADirectoryError):
        return False


# ------------------------------------------------------------------ leftovers


def _pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` runs that could be a photostereo run (a Python process)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        command = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return True  # no /proc to tell: assume it is one
    return b"python" in command or b"photostereo" in command


def _leftovers(real: Path) -> list[tuple[Path, int, str]]:
    """``(folder, pid, suffix)`` of every temporary folder of a run on ``real``, other than this process's."""
    pattern = re.compile(rf"\.{re.escape(real.name)}\.(\d+)-[a-z0-9_]+(\{PART}|\{OLD})")
    found = []
    with contextlib.suppress(FileNotFoundError, NotADirectoryError):
        for entry in os.scandir(real.parent):
            match = pattern.fullmatch(entry.name)
            path = Path(entry.path)
            if match and path not in _active and entry.is_dir(follow_symlinks=False):
                found.append((path, int(match[1]), match[2]))
    return sorted(found)


def clear_leftovers(real: Path, label: str) -> None:
    """Deal with the temporary folders that dead runs left beside OUTDIR ``real``.

    A live run's folder means that run is writing OUTDIR: refused. A dead run's
    previous contents (``.old``, named after its ``.part``) go back to OUTDIR when
    that is missing and the run's ``.part`` is still there (it was killed between
    its two renames); every other dead run's folder is removed. Each action is
    announced by a warning.
    """
    leftovers = _leftovers(real)
    for folder, pid, _ in leftovers:
        if pid != os.getpid() and _pid_alive(pid):
            raise PhotostereoError(f"{label}: another photostereo run (PID {pid}) is writing it ({folder.name}); "
                                   f"wait for it to end, or remove {folder.name} if there is no such run")
    parts = {folder.name.removesuffix(PART) for folder, _, suffix in leftovers if suffix == PART}
    for folder, pid, suffix in leftovers:
        if suffix == OLD and folder.name.removesuffix(OLD) in parts and not os.path.lexists(real):
            os.rename(folder, real)
            warnings.warn(f"{label}: put back the previous contents from {folder.name}, moved aside by a photostereo "
                          f"run (PID {pid}) that was killed while replacing them", PhotostereoWarning)
        elif suffix == OLD and not os.path.lexists(real):
            warnings.warn(f"{label}: {folder.name} holds what a killed photostereo run (PID {pid}) had begun to "
                          "delete; left as it is", PhotostereoWarning)
        else:
            shutil.rmtree(folder, ignore_errors=True)
            warnings.warn(f"{label}: removed {folder.name}, left by a photostereo run (PID {pid}) that ended "
                          "without cleaning up", PhotostereoWarning)


CACHE_PREFIX = ".photostereo-cache-"


def _host_tag() -> str:
    """This machine's name in letters, digits and ``_`` (a cache folder may be shared by several)."""
    return re.sub(r"\W", "_", socket.gethostname(), flags=re.ASCII) or "host"


@contextlib.contextmanager
def cache_folder(parent):
    """Yield a temporary folder ``.photostereo-cache-HOST-PID-XXXXXXXX`` in ``parent``; removed on leaving.

    Those that dead processes of this machine left in ``parent`` (``kill -9``) are
    removed first, each with a warning; other machines' are left alone.

    References
    ----------
    .. [1] The output-folder rules of the README, section "What OUTDIR holds" (temporary
           folder, one atomic move; Linux renameat2(2) for the exchange).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> from photostereo.outdir import cache_folder
    >>> with tempfile.TemporaryDirectory() as parent:
    ...     with cache_folder(parent) as cache:
    ...         print(Path(cache).name.startswith(".photostereo-cache-"), Path(cache).is_dir())
    ...     print(Path(cache).exists())
    True True
    False
    """
    parent = Path(parent)
    prefix = f"{CACHE_PREFIX}{_host_tag()}-"
    pattern = re.compile(rf"{re.escape(prefix)}(\d+)-[a-z0-9_]+")
    for entry in os.scandir(parent):
        match = pattern.fullmatch(entry.name)
        pid = int(match[1]) if match else None
        if pid is not None and pid != os.getpid() and entry.is_dir(follow_symlinks=False) and not _pid_alive(pid):
            shutil.rmtree(entry.path, ignore_errors=True)
            warnings.warn(f"{parent}: removed the image cache {entry.name}, left by a photostereo run (PID {pid}) "
                          "that ended without cleaning up", PhotostereoWarning)
    with tempfile.TemporaryDirectory(prefix=f"{prefix}{os.getpid()}-", dir=parent) as folder:
        yield folder


# --------------------------------------------------------------------- moving


@contextlib.contextmanager
def _signals_held():
    """Hold SIGINT, SIGTERM and SIGHUP inside: one that arrives is raised on leaving, never between.

    Only the main thread can change handlers; elsewhere nothing is held. A signal
    ignored before stays ignored.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    previous = {}
    for number in HELD_SIGNALS:
        if signal.getsignal(number) not in (signal.SIG_IGN, None):
            previous[number] = signal.signal(number, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
        if caught:
            signal.raise_signal(caught[0])


def _exchange(first: Path, second: Path) -> bool:
    """Swap two existing paths in one step (Linux ``renameat2(RENAME_EXCHANGE)``).

    Returns False where the system or the file system has no such call.
    """
    if not sys.platform.startswith("linux"):
        return False
    renameat2 = getattr(ctypes.CDLL(None, use_errno=True), "renameat2", None)
    if renameat2 is None:
        return False
    at_fdcwd, rename_exchange = -100, 2
    renameat2.argtypes = (ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint)
    if renameat2(at_fdcwd, os.fsencode(first), at_fdcwd, os.fsencode(second), rename_exchange) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OSError(code, os.strerror(code), str(second))


def _identity(path: Path):
    """``(device, inode, change time)`` of ``path``, or None: a folder made anew, or one whose
    entries changed, differs even where the file system reuses the inode number."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    return st.st_dev, st.st_ino, st.st_ctime_ns


def _same_inode(path: Path, identity) -> bool:
    """Whether ``path`` is still the inode of ``identity`` (a rename changes the change time)."""
    found = _identity(path)
    return found is not None and found[:2] == identity[:2]


def _rename_onto_empty(tmp: Path, real: Path, label: str, what: str) -> None:
    """Rename ``tmp`` onto ``real`` when that is missing or an empty folder; else refuse, ``real`` untouched."""
    try:
        os.rename(tmp, real)
    except OSError as exc:
        if exc.errno in (errno.ENOTEMPTY, errno.EEXIST, errno.ENOTDIR, errno.EISDIR):
            raise PhotostereoError(f"{label}: {what} during the run; it was left as it is and the results were "
                                   "discarded (run again, with --force to replace it)") from None
        raise


def _move_into_place(tmp: Path, real: Path, replace, label: str) -> Path | None:
    """Move the finished ``tmp`` onto ``real``; return the folder now holding the replaced contents, if any.

    ``replace`` is the identity of the folder that ``force`` may replace, or None.
    """
    if replace is None:
        _rename_onto_empty(tmp, real, label, "something other than an empty folder appeared there")
        return None
    if _identity(real) != replace:
        _rename_onto_empty(tmp, real, label, "was changed")
        return None
    if _exchange(tmp, real):
        if not _same_inode(tmp, replace):  # swapped for another folder in the meantime: undo
            _exchange(tmp, real)
            raise PhotostereoError(f"{label}: was replaced during the run; it was left as it is and the results "
                                   "were discarded")
        return tmp
    old = tmp.with_name(tmp.name.removesuffix(PART) + OLD)  # free: named after this run's own folder
    os.rename(real, old)
    try:
        if not _same_inode(old, replace):
            raise PhotostereoError(f"{label}: was replaced during the run; it was left as it is and the results "
                                   "were discarded")
        os.rename(tmp, real)
    except BaseException:
        with contextlib.suppress(OSError):
            os.rename(old, real)
        if old.exists():
            raise PhotostereoError(f"{label}: could not be replaced; its previous contents are in {old}") from None
        raise
    return old


@contextlib.contextmanager
def atomic_directory(target, force: bool = False, reads=()):
    """Yield a fresh temporary folder beside ``target``; move it into place on success.

    Parameters
    ----------
    target : str or Path
        OUTDIR; a symbolic link is followed.
    force : bool
        Replace a non-empty OUTDIR, but only the folder that is there now, and only
        once the new contents are complete.
    reads : iterable of str or Path or None
        The run's inputs, which OUTDIR may neither be nor contain.

    Raises
    ------
    PhotostereoError
        OUTDIR is refused (see :func:`check_output_folder`), another run is writing
        it, or at the end something other than an empty folder took its place.

    References
    ----------
    .. [1] The output-folder rules of the README, section "What OUTDIR holds" (temporary
           folder, one atomic move; Linux renameat2(2) for the exchange).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> from photostereo.outdir import atomic_directory
    >>> with tempfile.TemporaryDirectory() as parent:
    ...     with atomic_directory(Path(parent) / "out") as part:
    ...         _ = (part / "a.txt").write_text("done")
    ...         print((Path(parent) / "out").exists())
    ...     print((Path(parent) / "out" / "a.txt").read_text())
    False
    done
    """
    target = Path(target)
    real = check_output_folder(target, force=True, reads=reads)
    label = _label(target, real)
    clear_leftovers(real, label)  # may put back previous contents
    if not force and _holds_something(real):
        raise _not_empty(label)
    replace = _identity(real) if _holds_something(real) else None
    try:
        real.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{real.name}.{os.getpid()}-", suffix=PART, dir=real.parent))
        os.chmod(tmp, 0o777 & ~current_umask())
    except OSError as exc:
        raise PhotostereoError(f"{label}: cannot write output folder ({exc.strerror})") from None
    _active.add(tmp)
    try:
        try:
            yield tmp
        except BaseException as exc:
            shutil.rmtree(tmp, ignore_errors=True)
            _name_outdir(exc, tmp, target)
            raise
        _finish(tmp, real, replace, label)
    finally:
        _active.discard(tmp)


def _name_outdir(exc: BaseException, tmp: Path, target: Path) -> None:
    """Name OUTDIR, not the temporary folder, in an error about a file being written."""
    if isinstance(exc, PhotostereoError) and str(tmp) in str(exc):
        exc.args = (str(exc).replace(str(tmp), str(target)),)
    elif isinstance(exc, OSError) and exc.filename is not None and str(tmp) in str(exc.filename):
        exc.filename = str(exc.filename).replace(str(tmp), str(target))


def _finish(tmp: Path, real: Path, replace, label: str) -> None:
    """Move ``tmp`` into place and remove what it replaced; an interruption after the move says so."""
    old = None
    try:
        with _signals_held():
            old = _move_into_place(tmp, real, replace, label)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException as exc:
        if old is None and os.path.lexists(tmp):  # not moved: the results go
            shutil.rmtree(tmp, ignore_errors=True)
        elif isinstance(exc, KeyboardInterrupt):
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
            left = f"; {old.name} is left, for the next run on it to remove" if old and old.exists() else ""
            exc.add_note(f"{label} had been written in full{left}")
        raise
