"""README.md and docs/ agree with the code (no Blender: nothing is rendered or trained).

* Every command in a shell code block is checked: ``synthgen render ...`` resolves with ``--help``
  appended (its recipe, keys and values are validated, nothing is rendered); the other ``synthgen``
  subcommands must get past their argument parser; ``python -m synthgen.trainers.X ...`` must get past
  the trainer's config parser; ``python -m synthgen.MODULE`` must name a module; ``python bench/X.py
  --flag`` must name a script that has that flag. A ``$ command`` followed by a ``synthgen: error: ...``
  line must fail with exit 2 and print that line.
* Every dotted key in inline code (`` `render.samples` ``, `` `views.{r_min,r_max}` ``) is a recipe key or
  a trainer key.
* Placeholders: a path the user provides is written ``/path/to/...``; here it becomes a temporary path
  that exists (a file when its name has a suffix such as ``.ply``, else a folder). A YAML block whose
  first line is ``# NAME.yaml`` is written to ``NAME.yaml`` in the working folder, so ``recipe=NAME.yaml``
  resolves. Other placeholders (``DIR``, ``OUT``) only need to parse.
* No machine paths and no issue numbers; ``docs/configuration_keys.md`` is what
  :func:`synthgen.cli.keys_page.page` writes; the README holds ``.ci/run``'s test command verbatim.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import re
import shlex
from dataclasses import dataclass
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from synthgen import cli
from synthgen.cli import keys_page
from synthgen.cli.args import OneLineParser
from synthgen.generate.config import SplitConfig, all_keys
from synthgen.schema_help import config_keys

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
SHELL = {"", "bash", "sh", "shell", "console"}
FENCE = re.compile(r"^```([\w-]*)[^\n]*\n(.*?)^```", re.M | re.S)
PLACEHOLDER = re.compile(r"/path/to/[^\s,\]\}'\"]*")
FILE_SUFFIXES = (".ply", ".obj", ".glb", ".blend", ".json", ".yaml", ".pt", ".pth", ".hdr", ".exr", ".jpg", ".png")
OPERATORS = {"&&", "||", ";", "|", "&"}
REDIRECTS = {">", ">>", "<", "2>", "2>&1"}
TRAINERS = ("direct_pose", "aspect_keypoints", "curriculum")
NOT_KEYS = {"json", "yaml", "yml", "png", "jpg", "py", "csv", "txt", "ply", "log", "pt", "pth", "md", "tar"}
MACHINE_PATH = re.compile(r"(?<![\w.~])/(work|root|home|tmp|Users)(/|\b)|\.\./shared/")
ISSUE = re.compile(r"\b(issue|pull request|PR)s?\s*#?\d+", re.I)


@dataclass
class Shown:
    """One command shown on a page: where, its arguments, and the error line printed below it (if any)."""

    page: Path
    line: int
    argv: list[str]
    error: str | None = None

    def __str__(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line}: {shlex.join(self.argv)}"


class Parsed(Exception):
    """Raised in place of running a command once its arguments have been parsed."""


def blocks(text: str) -> list[tuple[str, str, int]]:
    """``(language, body, line of the body's first line)`` of every fenced code block."""
    return [(m.group(1), m.group(2), text.count("\n", 0, m.start(2)) + 1) for m in FENCE.finditer(text)]


def logical_lines(body: str, first: int) -> list[tuple[int, str]]:
    """Lines of a shell block with backslash continuations joined, each with its page line number."""
    out, pending, start = [], "", first
    for i, line in enumerate(body.splitlines()):
        if not pending:
            start = first + i
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        out.append((start, pending + line))
        pending = ""
    return out


def segments(line: str) -> list[list[str]]:
    """The simple commands of a shell line (split at ``&&``, ``;``, pipes), redirections cut off."""
    lexer = shlex.shlex(line, posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    out, current, redirected = [], [], False
    for token in lexer:
        if token in OPERATORS:
            out.append(current)
            current, redirected = [], False
        elif token in REDIRECTS:
            redirected = True
        elif not redirected:
            current.append(token)
    return [c for c in out + [current] if c]


def shown_commands(page: Path) -> list[Shown]:
    """Every command in the shell blocks of ``page`` (``$ `` prompts: the lines after one are its output)."""
    found = []
    for lang, body, first in blocks(page.read_text()):
        if lang not in SHELL:
            continue
        lines = logical_lines(body, first)
        prompted = any(text.startswith("$ ") for _, text in lines)
        for k, (number, text) in enumerate(lines):
            if prompted and not text.startswith("$ "):
                continue
            text = text[2:] if prompted else text
            output = [t for _, t in lines[k + 1:k + 2] if prompted and not t.startswith("$ ")]
            error = output[0] if output and output[0].startswith("synthgen: error:") else None
            found += [Shown(page, number, argv, error) for argv in segments(text)]
    return found


def yaml_files(pages=PAGES) -> dict[str, str]:
    """``{NAME.yaml: text}`` of every YAML block whose first line is ``# NAME.yaml``."""
    files = {}
    for page in pages:
        for lang, body, _ in blocks(page.read_text()):
            m = re.match(r"# ([\w.-]+\.ya?ml)\n", body)
            if lang in ("yaml", "yml") and m:
                files[m.group(1)] = body
    return files


def materialise(text: str, tmp: Path) -> str:
    """``text`` with each ``/path/to/...`` placeholder moved under ``tmp`` and created there."""
    def make(m: re.Match) -> str:
        path = tmp / m.group(0).lstrip("/")
        if path.suffix.lower() in FILE_SUFFIXES:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.touch()
        else:
            path.mkdir(parents=True, exist_ok=True)
        return str(path)

    return PLACEHOLDER.sub(make, text)


def program(argv: list[str]) -> tuple[str, list[str]]:
    """``(what, args)``: ``synthgen``, ``trainer:MODULE``, ``module:MODULE``, ``bench:SCRIPT`` or ``other``."""
    name = Path(argv[0]).name
    if name == "synthgen":
        return "synthgen", argv[1:]
    if name.startswith("python") and len(argv) > 2 and argv[1] == "-m" and argv[2].startswith("synthgen"):
        module = argv[2]
        if module in ("synthgen.cli", "synthgen.cli.__main__"):
            return "synthgen", argv[3:]
        kind = "trainer" if module.startswith("synthgen.trainers.") else "module"
        return f"{kind}:{module}", argv[3:]
    if name.startswith("python") and len(argv) > 1 and argv[1].startswith("bench/"):
        return f"bench:{argv[1]}", argv[2:]
    return "other", argv[1:]


ALL = [c for page in PAGES for c in shown_commands(page)]
CHECKED = [c for c in ALL if program(c.argv)[0] != "other"]


def test_the_pages_show_commands():
    kinds = {program(c.argv)[0].split(":")[0] for c in CHECKED}
    assert {"synthgen", "trainer", "bench"} <= kinds, kinds
    assert sum(program(c.argv)[1][:1] == ["render"] for c in CHECKED) >= 10


def run_synthgen(args: list[str], capsys) -> tuple[int, str]:
    """Exit code and stderr of ``synthgen ARGS`` run in-process: ``render`` resolves with ``--help``, the
    other subcommands stop once their arguments are parsed (exit 0)."""
    args = list(args)
    if args[:1] == ["render"] and not {"-h", "--help"} & set(args):
        if not any(a.startswith("recipe=") for a in args):
            args.insert(1, "recipe=linemod")  # what render uses when none is given: check the overrides too
        args.append("--help")
    try:
        code = cli.main(args)
    except Parsed:
        code = 0
    return code, capsys.readouterr().err


@pytest.fixture
def stop_after_parsing(monkeypatch):
    """Subcommands' argument parsers raise :class:`Parsed` instead of letting the command run."""
    real = OneLineParser.parse_or_exit_code

    def parse(self, argv, command):
        result = real(self, argv, command)
        if isinstance(result, argparse.Namespace):
            raise Parsed(command)
        return result

    monkeypatch.setattr(OneLineParser, "parse_or_exit_code", parse)


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    """A working folder holding the pages' ``# NAME.yaml`` recipes; ``/path/to`` placeholders live under it."""
    for name, text in yaml_files().items():
        (tmp_path / name).write_text(materialise(text, tmp_path))
    monkeypatch.chdir(tmp_path)
    return tmp_path


SYNTHGEN = [c for c in CHECKED if program(c.argv)[0] == "synthgen"]


@pytest.mark.parametrize("shown", SYNTHGEN, ids=str)
def test_synthgen_commands_resolve(shown, workdir, stop_after_parsing, capsys):
    args = [materialise(a, workdir) for a in program(shown.argv)[1]]
    code, err = run_synthgen(args, capsys)
    if shown.error:
        assert code == 2 and shown.error in err.splitlines(), f"{shown}\nexpected: {shown.error}\ngot: {err}"
    else:
        assert code == 0, f"{shown}\n{err}"


def trainer_parse(module: str, args: list[str], monkeypatch) -> tuple[object, int | None]:
    """``(schema dataclass, None)`` once ``python -m MODULE ARGS`` has parsed its config, or ``(None, exit code)``
    when parsing stopped (``--help``: 0, a bad key: 2)."""
    from synthgen.trainers import cli as trainer_cli
    from synthgen.trainers import config as trainer_config

    mod = importlib.import_module(module)
    real = trainer_config.load_train_config

    def parse(schema, argv, *a, **k):
        real(schema, argv, *a, **k)
        raise Parsed(schema)

    for owner in (trainer_config, trainer_cli, mod):
        if hasattr(owner, "load_train_config"):
            monkeypatch.setattr(owner, "load_train_config", parse)
    try:
        mod.main(list(args))
    except Parsed as done:
        return done.args[0], None
    except SystemExit as exc:
        return None, int(exc.code or 0)
    raise AssertionError(f"{module} {args}: ran without parsing its config through load_train_config")


TRAINER_COMMANDS = [c for c in CHECKED if program(c.argv)[0].startswith("trainer:")]


@pytest.mark.parametrize("shown", TRAINER_COMMANDS, ids=str)
def test_trainer_commands_parse(shown, workdir, monkeypatch, capsys):
    what, args = program(shown.argv)
    schema, code = trainer_parse(what.split(":", 1)[1], [materialise(a, workdir) for a in args], monkeypatch)
    assert schema is not None or code == 0, f"{shown}\n{capsys.readouterr().err}"


@pytest.mark.parametrize("shown", [c for c in CHECKED if program(c.argv)[0].startswith(("module:", "bench:"))],
                         ids=str)
def test_modules_and_bench_scripts_exist(shown):
    what, args = program(shown.argv)
    kind, name = what.split(":", 1)
    if kind == "module":
        assert importlib.util.find_spec(name) is not None, f"{shown}: no module {name}"
        return
    script = ROOT / name
    assert script.is_file(), f"{shown}: no script {name}"
    source = script.read_text()
    for flag in (a.split("=", 1)[0] for a in args if a.startswith("--")):
        assert f'"{flag}"' in source, f"{shown}: {name} has no option {flag}"


def trainer_keys(monkeypatch) -> set[str]:
    """Every dotted key of the shipped trainers' config schemas."""
    keys = set()
    for method in TRAINERS:
        schema, _ = trainer_parse(f"synthgen.trainers.{method}", ["data=unused"], monkeypatch)
        keys |= set(config_keys(OmegaConf.structured(schema)))
    return keys


def inline_spans(text: str) -> list[str]:
    """Inline code spans outside fenced blocks."""
    return re.findall(r"`([^`\n]+)`", FENCE.sub("", text))


DOTTED = re.compile(r"(?<![\w./$-])([a-z_]+)\.(\{[^}]*\}|[A-Za-z0-9_*]+)((?:\.(?:\{[^}]*\}|[A-Za-z0-9_]+))*)")


def dotted_names(span: str, sections: set[str]) -> list[str]:
    """``section.key`` names a span refers to (``views.{r_min,r_max}`` gives two; ``splits.NAME.x``
    gives ``splits.NAME.x``); names after a section that are file suffixes are skipped."""
    names = []
    for section, first, more in DOTTED.findall(span):
        if section not in sections:
            continue
        parts = [first, *more.split(".")[1:]]
        if section == "splits":
            if len(parts) < 2:
                continue
            section, parts = "splits.NAME", parts[1:]
        head = parts[0]
        for leaf in head.strip("{}").split(",") if head.startswith("{") else [head]:
            if leaf and leaf != "*" and leaf not in NOT_KEYS:
                names.append(f"{section}.{leaf}")
    return names


def test_inline_keys_exist(monkeypatch):
    recipe = set(all_keys()) | {f"splits.NAME.{k}" for k in config_keys(OmegaConf.structured(SplitConfig))}
    trainer = trainer_keys(monkeypatch)
    sections = {k.split(".")[0] for k in recipe | trainer if "." in k}
    assert {"render", "views", "loss", "detect"} <= sections
    bad = [f"{page.relative_to(ROOT)}: `{span}` names {name}"
           for page in PAGES for span in inline_spans(page.read_text())
           for name in dotted_names(span, sections) if name not in recipe | trainer]
    assert not bad, "\n".join(bad)


def test_inline_key_check_catches_a_renamed_key():
    assert dotted_names("render.{samples,sampels}=8", {"render"}) == ["render.samples", "render.sampels"]
    assert dotted_names("splits.train_photos.num_images=3", {"splits"}) == ["splits.NAME.num_images"]
    assert dotted_names("camera.json and synthgen.render.x", {"camera", "render"}) == []
    assert "render.sampels" not in set(all_keys())


def test_a_drifted_command_fails(workdir, stop_after_parsing, capsys):
    assert run_synthgen(["render", "recipe=linemod", "render.sampels=16"], capsys)[0] == 2
    assert run_synthgen(["render", "render.sampels=16"], capsys)[0] == 2
    assert run_synthgen(["validate", "DIR", "--geometri"], capsys)[0] == 2
    assert run_synthgen(["export-target", "DIR"], capsys)[0] == 2
    assert run_synthgen(["validate", "DIR", "--geometry"], capsys)[0] == 0


def test_shell_lines_are_split_as_a_shell_would():
    line = "python3.11 -m venv .venv && .venv/bin/synthgen render recipe=linemod > log.txt"
    assert segments(line) == [["python3.11", "-m", "venv", ".venv"], [".venv/bin/synthgen", "render", "recipe=linemod"]]
    joined = logical_lines("synthgen render a=1 \\\n    b=2\nsynthgen recipes", 5)
    assert [(n, t.split()) for n, t in joined] == [(5, ["synthgen", "render", "a=1", "b=2"]), (7, ["synthgen", "recipes"])]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_pages_hold_no_machine_paths_or_issue_numbers(page):
    text = page.read_text()
    bad = [f"{page.relative_to(ROOT)}:{text.count(chr(10), 0, m.start()) + 1}: {m.group(0)}"
           for pattern in (MACHINE_PATH, ISSUE) for m in pattern.finditer(text)]
    assert not bad, "\n".join(bad)


DATA_FILES = sorted(p for ext in ("json", "csv", "yaml") for p in (ROOT / "docs").rglob(f"*.{ext}"))


@pytest.mark.parametrize("path", DATA_FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_data_files_under_docs_hold_no_machine_paths(path):
    """The benchmarks' results beside the pages (results.json, ...) are published too: no paths of the machine."""
    text = path.read_text()
    bad = [f"{path.relative_to(ROOT)}:{text.count(chr(10), 0, m.start()) + 1}: {m.group(0)}"
           for m in MACHINE_PATH.finditer(text)]
    assert not bad, "\n".join(bad)


def test_configuration_keys_page_is_current():
    page = ROOT / keys_page.PAGE
    assert page.is_file() and page.read_text() == keys_page.page(), (
        f"{keys_page.PAGE} is out of date with the recipe schema; regenerate it: {keys_page.REGENERATE}")
    for key in ("render.samples", "views.r_min", "splits.NAME.recipe"):
        assert f"| `{key}` |" in page.read_text()
    assert keys_page.section_of("render.samples") == "render" and keys_page.section_of("seed") == keys_page.TOP
    assert all(name in keys_page.section_intros() for name in ("camera", "render", "splits.NAME"))


def test_readme_holds_the_ci_test_command_verbatim():
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    test_command = next(line for line in ci if "pytest" in line and "pip install" in line)
    assert test_command in (ROOT / "README.md").read_text().splitlines()
    main_job = "python3.11 -m venv .venv && .venv/bin/pip install -c constraints.txt -e . && .venv/bin/synthgen render recipe=linemod"
    assert main_job in (ROOT / "README.md").read_text().splitlines()


def test_readme_fits_on_a_page():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 170, f"README.md has {len(lines)} lines; move detail to a page under docs/"


LINK = re.compile(r"\]\(([^)\s#]+)(?:#[^)]*)?\)")


def local_links(page: Path) -> list[str]:
    """Relative link targets (images included) of a page's markdown links, anchors dropped."""
    return [t for t in LINK.findall(page.read_text()) if not re.match(r"[a-z][a-z0-9+.-]*:", t)]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page):
    broken = [t for t in local_links(page) if not (page.parent / t).exists()]
    assert not broken, f"{page.relative_to(ROOT)} links to missing files: {broken}"


def test_link_check_sees_a_broken_link(tmp_path):
    page = tmp_path / "p.md"
    page.write_text("[ok](p.md) ![pic](missing.png) [web](https://example.org/x) [here](#top)")
    assert local_links(page) == ["p.md", "missing.png"]
