"""argparse for the ``synthgen`` subcommands that take flags: errors as one line, not a usage dump."""

from __future__ import annotations

import argparse
import sys

from synthgen.errors import SynthgenError


class ArgError(SynthgenError):
    """A command-line argument is wrong; the message is one line."""


def usage_error(command: str, message) -> int:
    """Print the one-line ``synthgen: error: COMMAND: MESSAGE`` on stderr; returns 2, the exit code of bad input.

    Example: ``except SynthgenError as exc: return usage_error("export-targets", exc)``.
    """
    print(f"synthgen: error: {command}: {message}", file=sys.stderr)
    return 2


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

    def parse_or_exit_code(self, argv, command: str) -> argparse.Namespace | int:
        """Parsed arguments, or the exit code to return: 0 after ``--help``, 2 after printing the one-line error
        ``synthgen: error: COMMAND: ...`` on stderr. ``argv`` None means ``sys.argv[1:]``.

        Example::

            args = parser.parse_or_exit_code(argv, "validate")
            if isinstance(args, int):
                return args
        """
        try:
            return self.parse_args(sys.argv[1:] if argv is None else list(argv))
        except SystemExit as exc:  # --help
            return int(exc.code or 0)
        except ArgError as exc:
            return usage_error(command, exc)
