"""Recipe loading, overrides and validation errors (pure, no bpy)."""

import pytest

from synthgen.config import RecipeError, all_keys, content_fingerprint, load_recipe


def test_linemod_defaults_match_bop_lm():
    cfg = load_recipe("linemod")
    assert (cfg.camera.width, cfg.camera.height) == (640, 480)
    assert cfg.camera.fx == pytest.approx(572.4114) and cfg.camera.cy == pytest.approx(242.04899)
    assert (cfg.views.r_min, cfg.views.r_max) == (600, 1100)
    assert (cfg.views.elevation_min, cfg.views.elevation_max) == (0, 90)


def test_overrides_are_typed_and_dotted():
    cfg = load_recipe("linemod", ["render.samples=16", "seed=7", "objects.obj_ids=[1,3]", "render.denoise=false"])
    assert cfg.render.samples == 16 and cfg.seed == 7
    assert list(cfg.objects.obj_ids) == [1, 3] and cfg.render.denoise is False


@pytest.mark.parametrize("override, key", [
    ("render.sampels=3", "render.samples"),
    ("views.elevaton_max=10", "views.elevation_max"),
    ("num_image=3", "num_images"),
])
def test_unknown_key_suggests_closest(override, key):
    with pytest.raises(RecipeError) as err:
        load_recipe("linemod", [override])
    msg = str(err.value)
    assert override.split("=")[0] in msg and f"did you mean '{key}'" in msg and "\n" not in msg


@pytest.mark.parametrize("override, key", [
    ("render.samples=abc", "render.samples"),
    ("render.samples=-1", "render.samples"),
    ("views.r_min=2000", "views.r_min"),
    ("views.elevation_max=120", "views.elevation_max"),
    ("render.device=tpu", "render.device"),
    ("num_images=0", "num_images"),
    ("workers=0", "workers"),
    ("output.jpeg_quality=101", "output.jpeg_quality"),
    ("render=3", "render"),
    ("objects.source=/no/such/models", "objects.source"),
])
def test_bad_values_name_the_key(override, key):
    with pytest.raises(RecipeError) as err:
        load_recipe("linemod", [override])
    assert f"'{key}" in str(err.value) and "\n" not in str(err.value)


def test_recipe_extends_and_unknown_recipe(tmp_path, monkeypatch):
    (tmp_path / "recipes").mkdir()
    (tmp_path / "recipes" / "small.yaml").write_text("extends: linemod\nname: small\nnum_images: 3\nrender: {samples: 8}\n")
    monkeypatch.chdir(tmp_path)
    cfg = load_recipe("small")
    assert cfg.num_images == 3 and cfg.render.samples == 8 and cfg.views.r_min == 600
    with pytest.raises(RecipeError, match="did you mean 'small'"):
        load_recipe("smal")
    (tmp_path / "recipes" / "bad.yaml").write_text("extends: linemod\nrender: {smaples: 8}\n")
    with pytest.raises(RecipeError, match="bad.yaml: unknown key 'render.smaples'"):
        load_recipe("bad")


def test_own_recipe_file_extends_a_shipped_one_from_any_folder(tmp_path, monkeypatch):
    mine = tmp_path / "mine" / "small.yaml"
    mine.parent.mkdir()
    mine.write_text("extends: junkshop\nname: mine\nnum_images: 3\nrender: {samples: 8}\n")
    monkeypatch.chdir(tmp_path)  # outside the checkout: no ./recipes folder
    cfg = load_recipe("mine/small.yaml", ["seed=4"])
    assert (cfg.name, cfg.num_images, cfg.render.samples, cfg.seed) == ("mine", 3, 8, 4)
    assert cfg.scene.kind == load_recipe("junkshop").scene.kind == "junkshop"
    with pytest.raises(RecipeError, match="file 'mine/other.yaml' not found"):
        load_recipe("mine/other.yaml")


def test_fingerprint_ignores_workers_and_out_only():
    a = load_recipe("linemod", ["workers=1", "out=/tmp/a"])
    b = load_recipe("linemod", ["workers=2", "out=/tmp/b", "render.threads=1"])
    c = load_recipe("linemod", ["seed=1"])
    assert content_fingerprint(a) == content_fingerprint(b) != content_fingerprint(c)


def test_schema_lists_top_level_cli_keys():
    keys = all_keys()
    for k in ("out", "num_images", "frames_per_shard", "seed", "workers"):
        assert k in keys
