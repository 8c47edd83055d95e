"""The ``synthgen`` command line.

    synthgen render recipe=linemod out=DIR num_images=N frames_per_shard=F seed=S workers=W key.sub=value ...
    synthgen render --help                   # every recipe key with its default and one-line doc
    synthgen render recipe=clutter --help    # the values recipe clutter resolves to
    synthgen recipes                         # the shipped recipes and their descriptions
    synthgen validate DIR [--split NAME] [--geometry]
    synthgen aspects --mesh ape.ply [--out DIR] ...
    synthgen export-wds DIR OUT [--split NAME] [--per-shard N]
    synthgen export-coco DIR OUT.json [--split NAME]
    synthgen export-targets DIR [--split NAME] [--min-visib-fract F] [--out PATH]
    synthgen inspect DIR [--out DIR] [--images N]

Each flag-taking command's parsing lives in its module here (``synthgen.cli.validate`` ...); ``render`` and
``recipes`` are below.

Bad input prints one line ``synthgen: error: ...`` on stderr and exits with 2, before anything is written.
"""

from __future__ import annotations

import os
import sys
import warnings

from synthgen.errors import SynthgenError

USAGE = """usage: synthgen <command> [args]

commands:
  render   recipe=NAME [key=value ...]   render a BOP dataset (render --help: every key; recipe=NAME --help: its values)
  recipes                                the shipped recipes with their descriptions
  validate DIR [--split S] [--geometry]  check a dataset against the BOP layout and semantics (--geometry:
                                         masks and depth against its models/ posed by scene_gt)
  aspects  --mesh PATH [...]             viewpoint aspects and keypoints of a mesh
  export-wds DIR OUT [--per-shard N]     BOP imagewise webdataset shards (+ our labels)
  export-coco DIR OUT.json [--split S]   COCO instance annotations (boxes, mask RLE) for 2D detectors
  export-targets DIR [--split S]         BOP test targets of a split (objects per image) for BOP evaluation
  inspect  DIR [--out DIR] [--images N]  contact sheet, distribution plots and summary
"""


def _error(message: str, code: int = 2) -> int:
    print(f"synthgen: error: {message}", file=sys.stderr)
    return code


RENDER_USAGE = """usage: synthgen render [recipe=NAME|recipe=PATH.yaml] [key=value ...] [-h|--help]

Render a BOP dataset. recipe=NAME (default linemod) is ./recipes/NAME.yaml or a shipped recipe (synthgen
recipes lists them), recipe=PATH.yaml your own (its extends: NAME starts it from a shipped one); key=value
overrides (dotted keys, YAML values, e.g. objects.obj_ids=[1,5,6]) are applied last. synthgen render recipe=NAME [key=value ...] --help prints the values they resolve to.

keys (schema default; each recipe sets its own, see recipe=NAME --help):"""


def render_help() -> str:
    """``synthgen render --help``: the usage, then every recipe key with its schema default and one-line doc."""
    from synthgen.generate.config import recipe_key_rows
    from synthgen.schema_help import key_table

    return "\n".join([RENDER_USAGE, *key_table(recipe_key_rows())])


def resolved_recipe_help(recipe: str, overrides: list[str]) -> str:
    """``synthgen render recipe=NAME [key=value ...] --help``: the recipe those arguments resolve to, as YAML.

    Raises :class:`synthgen.generate.config.RecipeError` when the recipe or an override is bad.
    """
    from synthgen.generate.config import find_recipe, load_recipe, to_yaml

    cfg = load_recipe(recipe, overrides)
    given = " ".join([f"recipe={recipe}", *overrides])
    return f"# synthgen render {given} resolves to ({find_recipe(recipe)}):\n{to_yaml(cfg)}"


def _recipe_and_overrides(args: list[str]) -> tuple[str | None, list[str]]:
    """The ``recipe=`` value (None when not given) and the other arguments, help flags left out."""
    recipe = None
    overrides = []
    for a in args:
        if a.startswith("recipe="):
            recipe = a.split("=", 1)[1]
        elif a not in ("-h", "--help"):
            overrides.append(a)
    return recipe, overrides


def cmd_render(args: list[str]) -> int:
    """``synthgen render``: parse key=value arguments, validate the recipe, render. Returns the exit code."""
    from synthgen.generate.config import load_recipe
    from synthgen.generate.render import render_dataset

    recipe, overrides = _recipe_and_overrides(args)
    if any(a in ("-h", "--help") for a in args):
        if recipe is None:
            print(render_help())
            return 0
        try:
            print(resolved_recipe_help(recipe, overrides), end="")
        except SynthgenError as exc:
            return _error(str(exc), exc.exit_code)
        return 0
    recipe = recipe or "linemod"
    try:
        cfg = load_recipe(recipe, overrides)
        summary = render_dataset(cfg)
    except SynthgenError as exc:  # bad input exits 2 before anything is written; a failed worker exits 1
        return _error(str(exc), exc.exit_code)
    except OSError as exc:  # disk full, permissions: complete shards stay intact, re-run to resume
        where = f" ({exc.filename})" if exc.filename else ""
        return _error(f"{exc.strerror or exc}{where}; complete shards are kept, re-run to resume", 1)
    except KeyboardInterrupt:
        return _error("interrupted; complete shards are kept, re-run the same command to resume", 130)
    print(f"dataset: {summary.out.resolve()}")
    print(f"images: {summary.images_total} in {summary.shards_total} shard(s), {summary.images_rendered} rendered now")
    print(f"time: {summary.seconds:.1f} s, {summary.images_per_second:.2f} images/s, "
          f"peak worker RSS {summary.peak_worker_rss_mb:.0f} MiB")
    return 0


def cmd_recipes(args: list[str]) -> int:
    """``synthgen recipes``: one line per shipped recipe, its name and its ``description:``. Returns the exit code."""
    from synthgen.generate.config import shipped_recipes

    if any(a in ("-h", "--help") for a in args):
        print("usage: synthgen recipes\n\nThe recipes that ship with synthgen (use one with synthgen render recipe=NAME).")
        return 0
    if args:
        return _error(f"recipes: takes no arguments (got '{args[0]}')")
    recipes = shipped_recipes()
    width = max(map(len, recipes), default=0)
    for name, description in recipes.items():
        print(f"{name.ljust(width)}  {description}".rstrip())
    return 0


def cmd_validate(args: list[str]) -> int:
    """``synthgen validate DIR [--split S] [--geometry]``: exit 0 when valid, 1 listing every problem, 2 on usage errors."""
    from synthgen.cli import validate

    return validate.main(args)


def cmd_aspects(args: list[str]) -> int:
    """``synthgen aspects``: delegated to :func:`synthgen.cli.aspects.main`."""
    from synthgen.cli import aspects

    return aspects.main(args)


def cmd_export_wds(args: list[str]) -> int:
    """``synthgen export-wds DIR OUT``: delegated to :func:`synthgen.cli.export_wds.main`."""
    from synthgen.cli import export_wds

    return export_wds.main(args)


def cmd_export_coco(args: list[str]) -> int:
    """``synthgen export-coco DIR OUT.json``: delegated to :func:`synthgen.cli.export_coco.main`."""
    from synthgen.cli import export_coco

    return export_coco.main(args)


def cmd_export_targets(args: list[str]) -> int:
    """``synthgen export-targets DIR``: delegated to :func:`synthgen.cli.export_targets.main`."""
    from synthgen.cli import export_targets

    return export_targets.main(args)


def cmd_inspect(args: list[str]) -> int:
    """``synthgen inspect DIR``: delegated to :func:`synthgen.cli.inspect.main`."""
    from synthgen.cli import inspect

    return inspect.main(args)


COMMANDS = {"render": cmd_render, "recipes": cmd_recipes, "validate": cmd_validate, "aspects": cmd_aspects,
            "export-wds": cmd_export_wds, "export-coco": cmd_export_coco, "export-targets": cmd_export_targets,
            "inspect": cmd_inspect}


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``synthgen <command>``. Example: ``main(["render", "recipe=linemod", "num_images=2"])``."""
    argv = sys.argv[1:] if argv is None else argv
    warnings.formatwarning = lambda message, *args, **kwargs: f"synthgen: warning: {message}\n"
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if argv else 2
    command = COMMANDS.get(argv[0])
    if command is None:
        return _error(f"unknown command '{argv[0]}' (commands: {', '.join(COMMANDS)})")
    try:
        return command(argv[1:])
    except BrokenPipeError:  # the reader went away (synthgen render --help | head): no traceback
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
