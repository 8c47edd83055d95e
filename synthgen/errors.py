"""The one base class of the errors synthgen reports to its user.

Every error that ``synthgen`` turns into one line ``synthgen: error: ...`` on stderr derives from
:class:`SynthgenError` (a bad recipe, model, background or output folder, a failed worker...), so the
command line catches one class. Each class keeps its old home and its builtin base (``RecipeError`` is
still a ``ValueError``), so ``except ValueError`` around :func:`synthgen.generate.config.load_recipe` still works.
"""

from __future__ import annotations


class SynthgenError(Exception):
    """An error with a one-line message meant for the user; ``exit_code`` is what the CLI exits with.

    2 (the default) means bad input, found before anything is written; subclasses for failures of a run
    that has started (a render worker died) set 1.

    Example::

        class RecipeError(SynthgenError, ValueError):
            \"\"\"A recipe or override is invalid.\"\"\"
    """

    exit_code = 2
