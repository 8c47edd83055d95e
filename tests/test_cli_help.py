"""``synthgen render --help``, ``synthgen render recipe=NAME --help`` and ``synthgen recipes`` (no Blender)."""

import re

import yaml
from omegaconf import OmegaConf

from synthgen import cli
from synthgen.generate.config import SplitConfig, load_recipe, shipped_recipes_dir
from synthgen.schema_help import config_keys, field_help


def run(capsys, *argv):
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def key_line(help_text: str, key: str) -> str:
    return next(line for line in help_text.splitlines() if line.split("=", 1)[0].strip() == key)


def test_render_help_lists_every_key_with_its_default_and_doc(capsys):
    code, out, _ = run(capsys, "render", "--help")
    assert code == 0
    assert re.fullmatch(r"  render\.samples +  = 64    # Cycles samples per pixel .*", key_line(out, "render.samples"))
    assert re.fullmatch(r".* = \[point\]    # kinds of light .*", key_line(out, "lights.types"))
    for key in config_keys(OmegaConf.structured(load_recipe("linemod")), leaves_only=True):
        assert "    # " in key_line(out, key), key
    for key in field_help(SplitConfig):
        assert "    # " in key_line(out, f"splits.NAME.{key}")


def test_render_recipe_help_prints_the_values_the_recipe_resolves_to(capsys):
    code, out, _ = run(capsys, "render", "recipe=clutter", "render.samples=8", "--help")
    assert code == 0
    assert out.startswith("# synthgen render recipe=clutter render.samples=8 resolves to (")
    values = yaml.safe_load(out)
    assert values == OmegaConf.to_container(load_recipe("clutter", ["render.samples=8"]))
    assert values["scene"]["kind"] == "tabletop" and values["render"]["samples"] == 8


def test_render_recipe_help_with_a_bad_recipe_is_one_error_line(capsys):
    code, out, err = run(capsys, "render", "recipe=clutr", "--help")
    assert (code, out) == (2, "")
    assert err.startswith("synthgen: error: recipe: unknown recipe 'clutr' (did you mean 'clutter'?)")
    assert err.count("\n") == 1


def test_recipes_lists_every_shipped_recipe_with_its_description(capsys):
    code, out, _ = run(capsys, "recipes")
    assert code == 0
    lines = out.splitlines()
    names = sorted(p.stem for p in shipped_recipes_dir().glob("*.yaml"))
    assert [line.split()[0] for line in lines] == names
    for name, line in zip(names, lines):
        assert line.split(None, 1)[1] == load_recipe(name).description


def test_recipes_takes_no_arguments(capsys):
    assert run(capsys, "recipes", "clutter")[0] == 2
