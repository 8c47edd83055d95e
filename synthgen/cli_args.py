"""argparse for the ``synthgen`` subcommands that take flags: errors as one line, not a usage dump."""

from __future__ import annotations

import argparse


class ArgError(Exception):
    """A command-line argument is wrong; the message is one line."""


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` that raises :class:`ArgError` instead of printing usage and exiting.

    Example::

        p = OneLineParser(prog="synthgen inspect")
        try:
            args = p.parse_args(argv)
        except ArgError as exc:
            print(f"synthgen inspect: error: {exc}", file=sys.stderr)
    """

    def error(self, message):
        raise ArgError(message)
