"""The ``photostereo`` command: subcommands, and one line plus exit 2 for bad input."""

from __future__ import annotations

import importlib
import signal
import sys
import threading
import warnings
from contextlib import contextmanager

from photostereo.errors import PhotostereoError

SUBCOMMANDS = {
    "reconstruct": "normals, albedo, height and mesh from an image stack",
    "evaluate": "angular error of a normal map against a stack's ground truth",
    "calibrate": "light directions from a chrome sphere, intensities from a matte sphere",
    "view": "show a reconstruction in 3-D, or render a screenshot",
    "compare": "run several models on one stack; tables and figures",
    "integrate": "height map and mesh from a normal map",
}
"""Modules of photostereo.cli and their one-line help; each module has
``register(subparsers)``, which builds its parser and sets ``func``."""

EXIT_BAD_INPUT = 2
EXIT_SIGNAL_BASE = 128
"""Interrupted by signal N: exit 128 + N (Ctrl-C 130, SIGTERM 143, SIGHUP 129), as a shell reports it."""


def named_command(argv) -> str | None:
    """The subcommand that ``argv`` runs: its first word that is not an option, if it is one."""
    words = [word for word in argv if not word.startswith("-")]
    return words[0] if words and words[0] in SUBCOMMANDS else None


def build_parser(argv=None):
    """The ``argparse.ArgumentParser`` of the command (argparse imported here: see main).

    With ``argv``, only the subcommand it runs is built in full; the others are
    listed by name and help alone, so that a run imports no other subcommand's
    modules (``photostereo --help`` none at all). Without it, every subcommand is
    built.
    """
    import argparse

    parser = argparse.ArgumentParser(
        prog="photostereo",
        description="Photometric stereo for rough diffuse surfaces: normals, albedo, roughness, height and mesh.",
    )
    from photostereo import __version__

    parser.add_argument("--version", action="version", version=f"photostereo {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    chosen = named_command(argv) if argv is not None else None
    for name, text in SUBCOMMANDS.items():
        if argv is None or name == chosen:
            importlib.import_module(f"photostereo.cli.{name}").register(sub)
        else:
            sub.add_parser(name, help=text)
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
            argv = sys.argv[1:] if argv is None else list(argv)
            args = build_parser(argv).parse_args(argv)
            args.command_line = ["photostereo", *argv]  # as run, for the reports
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
