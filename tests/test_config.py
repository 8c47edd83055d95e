"""Recipe loading, overrides and validation errors (pure, no bpy)."""

import pytest

from omegaconf import OmegaConf

from synthgen.generate.config import RecipeError, all_keys, content_fingerprint, load_recipe, split_recipe, to_yaml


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
    ("render.background_samples=0", "render.background_samples"),
    ("render.targets_first=maybe", "render.targets_first"),
])
def test_bad_values_name_the_key(override, key):
    with pytest.raises(RecipeError) as err:
        load_recipe("linemod", [override])
    assert f"'{key}" in str(err.value) and "\n" not in str(err.value)


def test_targets_first_needs_background_samples_at_most_the_samples():
    with pytest.raises(RecipeError, match="^bad value for 'render.background_samples': must be <= render.samples = 8$"):
        load_recipe("clutter", ["render.targets_first=true", "render.samples=8", "render.background_samples=16"])
    assert load_recipe("clutter", ["render.samples=8", "render.background_samples=16"]).render.targets_first is False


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


def test_a_recipe_folder_extends_itself_from_any_working_folder(tmp_path, monkeypatch):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "base.yaml").write_text("extends: linemod\nrender: {samples: 8}\n")
    (mine / "small.yaml").write_text("extends: base\nname: small\nnum_images: 3\n")
    (mine / "by_path.yaml").write_text("extends: base.yaml\nnum_images: 4\n")
    elsewhere = tmp_path / "elsewhere"
    (elsewhere / "recipes").mkdir(parents=True)
    (elsewhere / "recipes" / "base.yaml").write_text("extends: linemod\nrender: {samples: 2}\n")  # not the sibling
    monkeypatch.chdir(elsewhere)
    small, by_path = load_recipe(str(mine / "small.yaml")), load_recipe(str(mine / "by_path.yaml"))
    assert (small.render.samples, small.num_images, by_path.render.samples, by_path.num_images) == (8, 3, 8, 4)
    assert load_recipe("base").render.samples == 2  # a bare name still finds ./recipes/ first
    (mine / "broken.yaml").write_text("extends: nothere\n")
    with pytest.raises(RecipeError, match="^extends: unknown recipe 'nothere'"):
        load_recipe(str(mine / "broken.yaml"))
    (mine / "a.yaml").write_text("extends: ../mine/b.yaml\n")  # the same files under growing relative paths
    (mine / "b.yaml").write_text("extends: ../mine/a.yaml\n")
    with pytest.raises(RecipeError, match="'extends' cycle"):
        load_recipe(str(mine / "a.yaml"))


def test_a_shipped_recipe_extends_what_the_working_folder_shadows(tmp_path, monkeypatch):
    (tmp_path / "recipes").mkdir()
    (tmp_path / "recipes" / "linemod.yaml").write_text("name: linemod\nrender: {samples: 7}\n")
    monkeypatch.chdir(tmp_path)
    assert load_recipe("clutter").render.samples == 7


def test_fingerprint_ignores_workers_and_out_only():
    a = load_recipe("linemod", ["workers=1", "out=/tmp/a"])
    b = load_recipe("linemod", ["workers=2", "out=/tmp/b", "render.threads=1"])
    c = load_recipe("linemod", ["seed=1"])
    assert content_fingerprint(a) == content_fingerprint(b) != content_fingerprint(c)


def test_schema_lists_top_level_cli_keys():
    keys = all_keys()
    for k in ("out", "num_images", "frames_per_shard", "seed", "workers"):
        assert k in keys


def _plain(node):
    return OmegaConf.to_container(node)


def test_a_split_composes_a_recipe_with_the_recipes_own_settings_kept():
    cfg = load_recipe("curriculum", ["render.samples=8", "camera.width=320"])
    shop, junkshop = split_recipe(cfg, "train_junkshop"), load_recipe("junkshop")
    for section in ("scene", "views", "lights", "materials", "output"):
        expected = _plain(junkshop[section]) | ({"split": "train_junkshop"} if section == "output" else {}) | (
            {"targets_max": 1} if section == "scene" else {})  # one object per image: a pose group is one object
        assert _plain(shop[section]) == expected, section
    assert list(shop.lights.types) == ["point", "spot", "area"] and shop.materials.hue_jitter == 0.02
    assert (shop.render.region, shop.render.auto_exposure, shop.render.glossy_bounces) == (False, True, 2)
    assert shop.render.samples == 8 and shop.camera.width == 320  # the command line reaches the split
    assert _plain(shop.objects) == _plain(cfg.objects) and _plain(shop.pose_groups) == _plain(cfg.pose_groups)
    assert shop.backgrounds.save_object_rgba and shop.name == "curriculum"
    assert shop.occluders.count_max == 1 and shop.occluders.visib_min == junkshop.occluders.visib_min
    assert split_recipe(cfg, "train_uniform").scene.kind == "none"


@pytest.mark.parametrize("override, words", [
    ("splits.train_junkshop.recipe=junksop",
     "splits.train_junkshop.recipe: unknown recipe 'junksop' (did you mean 'junkshop'?)"),
    ("splits.train_junkshop.recipe=cars", "splits.train_junkshop.recipe: recipe 'cars' has splits of its own"),
    ("splits.train_junkshop.recipe=mine/shop.yaml", "splits.train_junkshop.recipe: file 'mine/shop.yaml' not found"),
    ("splits.train_junkshop.recipee=junkshop", "did you mean 'splits.train_junkshop.recipe'"),
])
def test_a_bad_split_recipe_is_one_line_naming_the_key(override, words):
    with pytest.raises(RecipeError) as err:
        load_recipe("curriculum", [override])
    assert words in str(err.value) and "\n" not in str(err.value)


def test_a_user_recipe_composes_shipped_and_own_recipes(tmp_path, monkeypatch):
    (tmp_path / "recipes").mkdir()
    (tmp_path / "recipes" / "dim_shop.yaml").write_text(
        "extends: junkshop\nname: dim_shop\ncamera: {width: 64}\nlights: {count_max: 5, ambient_max: 0.6}\n")
    (tmp_path / "mine.yaml").write_text(
        "extends: linemod\npose_groups: {size: 2}\nsplits:\n  plain: {num_images: 2}\n"
        "  shop: {num_images: 2, recipe: junkshop}\n  dim: {num_images: 2, recipe: dim_shop}\n")
    monkeypatch.chdir(tmp_path)
    cfg = load_recipe("mine.yaml")
    plain, shop, dim = (split_recipe(cfg, n) for n in ("plain", "shop", "dim"))
    assert plain.scene.kind == "none" and shop.scene.kind == dim.scene.kind == "junkshop"
    assert _plain(shop.lights) == _plain(load_recipe("junkshop").lights) and shop.pose_groups.size == 2
    assert (dim.lights.count_max, dim.lights.ambient_max, dim.lights.tint) == (5, 0.6, 0.3)
    assert dim.camera.width == 640  # the camera is shared by all splits: the dataset's, not dim_shop's
    (tmp_path / "recipes" / "bad_shop.yaml").write_text("extends: junkshop\nlights: {count_mx: 5}\n")
    with pytest.raises(RecipeError, match=r"splits.shop.recipe \(bad_shop\): unknown key 'lights.count_mx'"):
        load_recipe("mine.yaml", ["splits.shop.recipe=bad_shop"])


def test_a_composed_recipe_counts_in_the_fingerprint_and_is_saved_by_name(tmp_path, monkeypatch):
    (tmp_path / "recipes").mkdir()
    shop = tmp_path / "recipes" / "shop.yaml"
    shop.write_text("extends: junkshop\nlights: {count_max: 5}\n")
    (tmp_path / "recipes" / "mine.yaml").write_text(
        "extends: linemod\nsplits:\n  a: {num_images: 2, recipe: shop}\n  b: {num_images: 2}\n")
    monkeypatch.chdir(tmp_path)
    before = content_fingerprint(load_recipe("mine"))
    shop.write_text("extends: junkshop\nlights: {count_max: 4}\n")
    assert content_fingerprint(load_recipe("mine")) != before
    saved = to_yaml(load_recipe("mine"))
    assert "recipe: shop" in saved and saved.count("recipe:") == 1  # written where set only
    assert "recipe:" not in to_yaml(load_recipe("cars"))
