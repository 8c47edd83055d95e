"""The recipe-key reference page, ``docs/configuration_keys.md``, written from the schema that
``synthgen render --help`` prints (:func:`synthgen.generate.config.recipe_key_rows`)::

    python -m synthgen.cli.keys_page > docs/configuration_keys.md

``tests/test_docs.py`` fails when the page in the checkout differs from :func:`page`, so a key added to
the schema reaches the page by running that command.
"""

from __future__ import annotations

import dataclasses
import re
import sys

REGENERATE = "python -m synthgen.cli.keys_page > docs/configuration_keys.md"
PAGE = "docs/configuration_keys.md"
TOP = "top level"


def _cell(text: str) -> str:
    """``text`` safe inside a markdown table cell (pipes escaped)."""
    return text.replace("|", "\\|")


def section_of(key: str) -> str:
    """The section a dotted key is listed under: its first part, ``splits.NAME`` for split keys, else ``top level``.

    Example: ``section_of("render.samples")  # 'render'``.
    """
    if key.startswith("splits.NAME."):
        return "splits.NAME"
    return key.split(".", 1)[0] if "." in key else TOP


def section_intros() -> dict[str, str]:
    """Section name -> the first sentence of its schema class's docstring.

    Example: ``section_intros()["camera"]  # 'Pinhole intrinsics in pixels (OpenCV convention) ...'``.
    """
    from synthgen.generate.config import Recipe, SplitConfig

    recipe = Recipe(name="x")
    classes = {f.name: type(getattr(recipe, f.name)) for f in dataclasses.fields(Recipe)}
    classes = {name: cls for name, cls in classes.items() if dataclasses.is_dataclass(cls)}
    classes["splits.NAME"] = SplitConfig
    paragraphs = {name: " ".join((cls.__doc__ or "").strip().split("\n\n")[0].split()) for name, cls in classes.items()}
    return {name: re.split(r"(?<=\.)\s+(?=[A-Z`])", text)[0] for name, text in paragraphs.items()}


def page() -> str:
    """The whole markdown page: a header naming :data:`REGENERATE`, then one table per section.

    Example: ``page().splitlines()[0]  # '# Recipe keys'``.
    """
    from synthgen.generate.config import recipe_key_rows

    lines = ["# Recipe keys", "",
             "Every key a recipe file or a `key=value` override can set, with the schema's default and what it "
             "means; each recipe sets its own values over these (`synthgen render recipe=NAME --help` prints "
             "them). This page is generated from the same schema as `synthgen render --help`; after a schema "
             f"change, regenerate it with `{REGENERATE}`.", ""]
    intros = section_intros()
    sections: dict[str, list[tuple[str, str, str]]] = {}
    for row in recipe_key_rows():
        sections.setdefault(section_of(row[0]), []).append(row)
    for section, rows in sections.items():
        lines += [f"## {section}" if section == TOP else f"## `{section}`", ""]
        if section in intros:
            lines += [_cell(intros[section]), ""]
        lines += ["| key | default | meaning |", "|---|---|---|"]
        lines += [f"| `{key}` | `{_cell(default)}` | {_cell(text)} |" for key, default, text in rows]
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Print :func:`page` (``python -m synthgen.cli.keys_page > docs/configuration_keys.md``); returns 0."""
    args = sys.argv[1:] if argv is None else argv
    if args:
        print(f"usage: {REGENERATE}", file=sys.stderr)
        return 0 if args[0] in ("-h", "--help") else 2
    sys.stdout.write(page())
    return 0


if __name__ == "__main__":
    sys.exit(main())
