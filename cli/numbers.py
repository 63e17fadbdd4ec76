"""Numbers on the command line, read as strictly as the files' numbers (:func:`photostereo.io.number_table`).

Python's ``float`` and ``int`` take ``1_5`` (as 15), full-width and other non-ASCII
digits and surrounding whitespace, none of which a user means on a command line:
``--trim 1_5,0.2`` ran with a dark fraction of 15. Every numeric option goes through
:func:`plain_number` here, by :func:`number` (an argparse action) or by the parsers of
the options that hold several numbers (``--trim``, ``--budgets``, ``--memory``).
"""

from __future__ import annotations

import argparse
import re

INTEGER = re.compile(r"[+-]?\d+", re.ASCII)
"""An integer as a command line writes it: ASCII digits with an optional sign."""

KINDS = {float: "a number", int: "an integer"}


def plain_number(text: str, option: str, kind=float):
    """``text`` as a ``kind`` (float or int), read only where it is a plain ASCII decimal.

    Parameters
    ----------
    text : str
        The token as given.
    option : str
        The option it was given to, for the message (e.g. ``"--max-iter"``).
    kind : type
        ``float`` (a :data:`photostereo.io.NUMBER`: ``1e-3``, ``-.5``, ``inf``, ``nan``;
        the option's own check refuses what it does not allow) or ``int``
        (:data:`INTEGER`).

    Raises
    ------
    PhotostereoError
        Naming the option and the token, e.g. for ``1_5``, ``１５`` or `` 15``.

    References
    ----------
    .. [1] PEP 515 (underscores in numeric literals), which ``float`` and ``int``
           accept in strings too.

    Examples
    --------
    >>> plain_number("1e-3", "--k"), plain_number("-1", "--tile-rows", int)
    (0.001, -1)
    >>> plain_number("1_5", "--max-iter", int)
    Traceback (most recent call last):
    ...
    photostereo.errors.PhotostereoError: --max-iter: '1_5' is not an integer (ASCII digits, e.g. 15)
    """
    from photostereo.errors import PhotostereoError
    from photostereo.io import NUMBER

    pattern, example = (INTEGER, "15") if kind is int else (NUMBER, "15, 0.5 or 1e-3")
    if not isinstance(text, str) or pattern.fullmatch(text) is None:
        raise PhotostereoError(f"{option}: {text!r} is not {KINDS[kind]} (ASCII digits, e.g. {example})")
    return kind(text)


def number(kind=float):
    """An argparse action that stores its value(s) read by :func:`plain_number` as ``kind``.

    A bad token is a :class:`~photostereo.errors.PhotostereoError` naming the option,
    which the command prints as one line (exit 2). Defaults are kept as given.

    Examples
    --------
    >>> parser = argparse.ArgumentParser()
    >>> _ = parser.add_argument("--size", nargs=2, action=number(int))
    >>> parser.parse_args(["--size", "96", "64"]).size
    [96, 64]
    """

    class Number(argparse.Action):
        def __call__(self, parser, namespace, values, option_string=None):
            read = [plain_number(v, option_string or self.dest, kind) for v in values] \
                if isinstance(values, list) else plain_number(values, option_string or self.dest, kind)
            setattr(namespace, self.dest, read)

    Number.__name__ = f"{kind.__name__}_number"
    return Number
