"""The ``photostereo`` command: subcommands, and one line plus exit 2 for bad input."""

from __future__ import annotations

import argparse
import importlib
import sys
import warnings
from contextlib import contextmanager

from photostereo.errors import PhotostereoError

SUBCOMMANDS = ("reconstruct", "evaluate", "calibrate", "view", "compare", "integrate")
"""Modules of photostereo.cli, each with ``register(subparsers)`` setting ``func``."""

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


def build_parser() -> argparse.ArgumentParser:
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


@contextmanager
def one_line_warnings():
    """Print each warning raised inside as one line, ``photostereo: warning: ...``, on stderr."""

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"photostereo: warning: {message}", file=sys.stderr, flush=True)

    with warnings.catch_warnings():
        warnings.showwarning = show
        yield


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        with one_line_warnings():
            return int(args.func(args) or 0)
    except PhotostereoError as exc:
        print(f"photostereo: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as exc:
        where = exc.filename if exc.filename is not None else "file system"
        print(f"photostereo: error: {where}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("photostereo: interrupted; no partial output was left", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
