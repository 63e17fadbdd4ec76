"""The ``photostereo`` command: subcommands, and one line plus exit 2 for bad input."""

from __future__ import annotations

import importlib
import signal
import sys
import threading
import warnings
from contextlib import contextmanager

from photostereo.errors import PhotostereoError

SUBCOMMANDS = ("reconstruct", "evaluate", "calibrate", "view", "compare", "integrate")
"""Modules of photostereo.cli, each with ``register(subparsers)`` setting ``func``."""

EXIT_BAD_INPUT = 2
EXIT_SIGNAL_BASE = 128
"""Interrupted by signal N: exit 128 + N (Ctrl-C 130, SIGTERM 143, SIGHUP 129), as a shell reports it."""


def build_parser():
    """The ``argparse.ArgumentParser`` of every subcommand (argparse imported here: see main)."""
    import argparse

    parser = argparse.ArgumentParser(
        prog="photostereo",
        description="Photometric stereo for rough diffuse surfaces: normals, albedo, roughness, height and mesh.",
    )
    from photostereo import __version__

    parser.add_argument("--version", action="version", version=f"photostereo {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in SUBCOMMANDS:
        importlib.import_module(f"photostereo.cli.{name}").register(sub)
    return parser


def one_line(text) -> str:
    """``text`` with every control character escaped (a newline in a file name gives ``\\n``)."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))


def say(kind: str, text) -> None:
    """Print ``photostereo: KIND: TEXT`` on stderr as exactly one line."""
    print(f"photostereo: {kind}: {one_line(text)}", file=sys.stderr, flush=True)


@contextmanager
def one_line_warnings():
    """Print each warning raised inside as one line, ``photostereo: warning: ...``, on stderr."""

    def show(message, category, filename, lineno, file=None, line=None):
        say("warning", message)

    with warnings.catch_warnings():
        warnings.showwarning = show
        yield


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised where the run is, so that it cleans up as after Ctrl-C."""

    def __init__(self, signum: int):
        super().__init__()
        self.signum = signum


@contextmanager
def signals_as_interrupts():
    """Turn SIGTERM and SIGHUP into :class:`Terminated` inside.

    A signal ignored before stays ignored; outside the main thread, where handlers
    cannot be set, nothing changes.
    """

    def interrupt(signum, frame):
        raise Terminated(signum)

    previous = {}
    for name in ("SIGTERM", "SIGHUP") if threading.current_thread() is threading.main_thread() else ():
        number = getattr(signal, name, None)
        if number is not None and signal.getsignal(number) is not signal.SIG_IGN:
            previous[number] = signal.signal(number, interrupt)
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)


OPENCV_NO_MEMORY = -4
"""``cv2.error.code`` of a failed allocation (``StsNoMem``)."""


def out_of_memory(exc: Exception) -> str | None:
    """`` (what failed)`` when ``exc`` is an allocation failure (NumPy's or OpenCV's), else None."""
    if isinstance(exc, MemoryError):
        return f" ({exc})" if str(exc) else ""
    if type(exc).__module__.startswith("cv2") and getattr(exc, "code", None) == OPENCV_NO_MEMORY:
        return f" (OpenCV: {getattr(exc, 'err', '') or 'allocation failed'})"
    return None


def memory_advice(args) -> str:
    """What to change after running out of memory, naming ``--memory`` where the command has it."""
    if not hasattr(args, "memory"):
        return "free memory or give a smaller input"
    from photostereo.tiles import default_memory_budget, format_bytes

    now = args.memory or f"the default, {format_bytes(default_memory_budget())}"
    return f"lower --memory (now {now}) so that the images are kept on disk and estimated in bands"


def main(argv=None) -> int:
    args = None
    try:
        with signals_as_interrupts():
            # The parser imports argparse and every subcommand: here, inside, so that Ctrl-C
            # during start-up is one line too.
            args = build_parser().parse_args(argv)
            with one_line_warnings():
                return int(args.func(args) or 0)
    except PhotostereoError as exc:
        say("error", exc)
        return EXIT_BAD_INPUT
    except OSError as exc:
        where = exc.filename if exc.filename is not None else "file system"
        say("error", f"{where}: {exc.strerror or exc}")
        return EXIT_BAD_INPUT
    except Exception as exc:
        detail = out_of_memory(exc)
        if detail is None:
            raise
        say("error", f"out of memory{detail}; {memory_advice(args)}; no partial output was left")
        return EXIT_BAD_INPUT
    except KeyboardInterrupt as exc:
        signum = getattr(exc, "signum", signal.SIGINT)
        how = "interrupted" if signum == signal.SIGINT else f"interrupted by {signal.Signals(signum).name}"
        # A note says what happened when the interruption came after the output was complete.
        outcome = "; ".join(getattr(exc, "__notes__", [])) or "no partial output was left"
        print(f"photostereo: {one_line(f'{how}; {outcome}')}", file=sys.stderr, flush=True)
        return EXIT_SIGNAL_BASE + signum


if __name__ == "__main__":
    sys.exit(main())
