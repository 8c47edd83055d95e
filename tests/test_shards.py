"""Output-folder ownership rules of ``shards.prepare_output`` (pure: no rendering)."""

from __future__ import annotations

import json

import pytest

from synthgen import __version__
from synthgen.config import load_recipe
from synthgen.shards import META_FILE, OutputError, declared_splits, prepare_output


def test_resume_refuses_another_recipe_and_another_synthgen_version(tmp_path):
    out = tmp_path / "ds"
    cfg = load_recipe("linemod", [f"out={out}", "num_images=4"])
    assert prepare_output(out, cfg) == "new"
    assert prepare_output(out, cfg) == "resume"
    with pytest.raises(OutputError, match="different recipe"):
        prepare_output(out, load_recipe("linemod", [f"out={out}", "num_images=5"]))
    meta = json.loads((out / META_FILE).read_text())
    (out / META_FILE).write_text(json.dumps({**meta, "synthgen_version": "0.0.1"}))
    with pytest.raises(OutputError, match=f"synthgen 0.0.1 \\(this is {__version__}\\)"):
        prepare_output(out, cfg)
    assert prepare_output(out, load_recipe("linemod", [f"out={out}", "num_images=4", "overwrite=true"])) == "new"


def test_declared_splits(tmp_path):
    out = tmp_path / "cars"
    prepare_output(out, load_recipe("cars", [f"out={out}"]))
    assert declared_splits(out) == ["train_pbr", "val", "test"]
    assert declared_splits(tmp_path / "nothing") == ["train_pbr"]
