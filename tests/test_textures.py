"""PBR texture sets (materials.textures_dir) and HDRI world light (lights.hdri_dir): folder scanning, one-line
errors naming the key, per-frame draws on their own stream, and (bpy) the texture and the HDRI reach the render."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from synthgen.dataset import bop_io
from synthgen.blender_scenes.tabletop import tabletop_props
from synthgen.generate.config import RecipeError
from synthgen.models import load_models
from synthgen.generate.props import Prop
from synthgen.generate.textures import draw_textures, find_hdris, find_texture_sets

from .conftest import run_cli
from .test_planning import planner_for, table_environment
from .test_render_scenes import SMALL_3D, render


def checker(size: int = 64, cell: int = 8, a=(0, 0, 255), b=(0, 255, 0)) -> np.ndarray:
    """A BGR checker of colours ``a`` and ``b`` (default red and green)."""
    yy, xx = np.mgrid[:size, :size]
    odd = ((yy // cell + xx // cell) % 2).astype(bool)
    return np.where(odd[..., None], np.uint8(b), np.uint8(a)).astype(np.uint8)


def write_set(folder: Path, prefix: str, normal: str = "NormalGL", ext: str = "png", displacement: bool = False):
    """A 64x64 PBR set: red/green checker colour, mid roughness, flat normal, optional height noise."""
    folder.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / f"{prefix}_Color.{ext}"), checker())
    cv2.imwrite(str(folder / f"{prefix}_Roughness.{ext}"), np.full((64, 64), 128, np.uint8))
    cv2.imwrite(str(folder / f"{prefix}_{normal}.{ext}"), np.tile(np.uint8([255, 128, 128]), (64, 64, 1)))
    if displacement:
        noise = np.random.default_rng(0).integers(0, 256, (64, 64)).astype(np.uint8)
        cv2.imwrite(str(folder / f"{prefix}_Displacement.{ext}"), noise)


def write_hdri(path: Path, bgr=(1.0, 0.0, 0.0)) -> Path:
    """A 32x64 uniform equirectangular Radiance map (default pure blue)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.tile(np.float32(bgr), (32, 64, 1)))
    return path


@pytest.fixture(scope="module")
def models():
    return load_models("builtin")


@pytest.fixture(scope="module")
def assets(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("assets")
    write_set(root / "textures" / "Checker01_1K-PNG", "Checker01_1K", displacement=True)
    write_set(root / "textures", "checker02", normal="Normal", ext="jpg")  # flat layout, DirectX normal
    return root / "textures", write_hdri(root / "hdris" / "blue.hdr").parent


def test_sets_are_found_in_set_folders_and_flat_sorted_with_their_maps(tmp_path):
    write_set(tmp_path / "Wood049_1K-JPG", "Wood049_1K", ext="jpg", displacement=True)
    write_set(tmp_path, "bricks", normal="NormalDX")
    cv2.imwrite(str(tmp_path / "Metal_Roughness.png"), np.zeros((8, 8), np.uint8))  # no colour map: no set
    (tmp_path / "readme.txt").write_text("not a texture")
    sets = find_texture_sets(tmp_path)
    assert [s.name for s in sets] == ["Wood049_1K-JPG/Wood049_1K", "bricks"]  # sorted by name
    wood, bricks = sets
    assert (wood.color, wood.roughness, wood.normal, wood.displacement) == (
        "Wood049_1K-JPG/Wood049_1K_Color.jpg", "Wood049_1K-JPG/Wood049_1K_Roughness.jpg",
        "Wood049_1K-JPG/Wood049_1K_NormalGL.jpg", "Wood049_1K-JPG/Wood049_1K_Displacement.jpg")
    assert not wood.normal_directx and bricks.normal_directx and bricks.normal == "bricks_NormalDX.png"
    assert bricks.displacement == ""
    (tmp_path / "BRICKS_COLOR.PNG").write_bytes((tmp_path / "bricks_Color.png").read_bytes())  # any case
    assert [s.name for s in find_texture_sets(tmp_path)] == ["BRICKS", "Wood049_1K-JPG/Wood049_1K", "bricks"]


def one_line_error(fn, *args) -> str:
    with pytest.raises(RecipeError) as exc:
        fn(*args)
    message = str(exc.value)
    assert "\n" not in message
    return message


def test_bad_texture_and_hdri_folders_are_one_line_errors_naming_the_key(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    no_sets = tmp_path / "no_sets"
    no_sets.mkdir()
    cv2.imwrite(str(no_sets / "wood_Roughness.png"), np.zeros((8, 8), np.uint8))
    (no_sets / "broken_Color.jpg").write_bytes(b"not a jpeg at all")
    (no_sets / "fake.hdr").write_bytes(b"P6 not radiance")
    (no_sets / "fake.exr").write_bytes(b"\x00\x00\x00\x00")
    for folder, words in ((tmp_path / "missing", "does not exist"), (empty, "is empty"),
                          (no_sets, "no usable texture set")):
        message = one_line_error(find_texture_sets, folder)
        assert "'materials.textures_dir'" in message and str(folder) in message and words in message
    for folder, words in ((tmp_path / "missing", "does not exist"), (empty, "is empty"),
                          (no_sets, "no readable .hdr/.exr")):
        message = one_line_error(find_hdris, folder)
        assert "'lights.hdri_dir'" in message and str(folder) in message and words in message


def test_hdris_are_found_recursively_and_sorted(tmp_path):
    write_hdri(tmp_path / "outdoor" / "park.hdr")
    write_hdri(tmp_path / "a.HDR")
    (tmp_path / "notes.txt").write_text("x")
    assert find_hdris(tmp_path) == ["a.HDR", "outdoor/park.hdr"]


def test_props_sharing_a_material_share_a_set_and_lamps_models_keep_theirs(assets):
    sets = find_texture_sets(assets[0])
    props = tabletop_props(np.random.default_rng(3)) + [Prop("box", emission=4.0), Prop("model", obj_id=1)]
    names = draw_textures(np.random.default_rng(0), props, sets)
    assert len(set(names[:5])) == 1 and names[0] in {s.name for s in sets}  # table top and its four legs
    assert all(names[5:8]) and names[-2:] == ["", ""]  # floor, walls textured; lamp shade and model not


def strip_dressing(spec) -> dict:
    d = spec.to_dict()
    for p in d["props"]:
        p.pop("texture")
    d.pop("world"), d.pop("layout_textures")
    return d


@pytest.mark.parametrize("recipe, overrides", [
    ("clutter", ()), ("linemod", ("occluders.count_min=1", "occluders.count_max=2", "distractors.count_min=1",
                                   "distractors.count_max=2"))])
def test_textures_and_hdris_draw_from_their_own_stream(models, assets, recipe, overrides):
    textures, hdris = assets
    plain = planner_for(models, recipe, *overrides)
    dressed = planner_for(models, recipe, *overrides, f"materials.textures_dir={textures}",
                          f"lights.hdri_dir={hdris}")
    fresh = planner_for(models, recipe, *overrides, f"materials.textures_dir={textures}", f"lights.hdri_dir={hdris}")
    for i in range(3):
        a, b = plain.plan(i), dressed.plan(i)
        assert strip_dressing(a) == strip_dressing(b)  # nothing else of the frame moves
        assert a.world is None and not any(p.texture for p in a.props)
        assert b.world.hdri == "blue.hdr" and 0 <= b.world.rotation_deg < 360
        assert b.world.strength == b.ambient
        assert all(p.texture for p in b.props if p.shape != "model")
    assert fresh.plan(2).to_dict() == dressed.plan(2).to_dict()  # a frame does not depend on those before it


def test_interior_furniture_gets_a_set_per_frame(models, assets):
    env, _ = table_environment()
    planner = planner_for(models, "junkshop", "views.r_min=500", "views.r_max=900",
                          f"materials.textures_dir={assets[0]}", environment=env)
    specs = [planner.plan(i) for i in range(6)]
    names = {s.name for s in find_texture_sets(assets[0])}
    for s in specs:
        assert len(s.layout_textures) == len(env.layout.props) and set(s.layout_textures) <= names
    assert len({tuple(s.layout_textures) for s in specs}) > 1  # drawn per frame, not once per interior


def test_cli_bad_texture_or_hdri_folder_is_one_line_exit_2_nothing_written(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    for key in ("materials.textures_dir", "lights.hdri_dir"):
        out = tmp_path / f"never_{key}"
        result = run_cli("render", "recipe=clutter", f"out={out}", "num_images=1", "progress=false",
                         f"{key}={empty}")
        assert result.returncode == 2, result.stderr
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and key in lines[0] and str(empty) in lines[0], lines
        assert not out.exists()


def rgb_frames(out: Path) -> np.ndarray:
    return np.stack([bop_io.load_rgb(bop_io.rgb_path(out / "train_pbr" / "000000", i)).astype(float)
                     for i in range(2)])


def green_fraction(rgb: np.ndarray) -> float:
    """Fraction of pixels that are clearly green (the checker's green cells; nothing else in clutter is)."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return float(((g > 40) & (g > 2 * r) & (g > 2 * b)).mean())


@pytest.mark.bpy
def test_texture_sets_and_hdri_reach_the_clutter_render(tmp_path, assets):
    textures, hdris = assets
    common = [*SMALL_3D, "num_images=2", "scene.targets_min=1", "scene.targets_max=2", "distractors.count_min=1",
              "distractors.count_max=2", "lights.ambient_min=1.0", "lights.ambient_max=1.0"]
    base = rgb_frames(render(tmp_path / "base", "clutter", *common))
    tex_out = render(tmp_path / "tex", "clutter", *common, f"materials.textures_dir={textures}")
    hdri_out = render(tmp_path / "hdri", "clutter", *common, f"lights.hdri_dir={hdris}")
    tex, hdri = rgb_frames(tex_out), rgb_frames(hdri_out)
    for i in range(2):
        assert green_fraction(base[i]) < 0.01
        assert green_fraction(tex[i]) > 0.1, green_fraction(tex[i])  # the table, floor, walls wear the checker
    labels = json.loads((tex_out / "train_pbr/000000/synthgen_labels.json").read_text())
    names = {s.name for s in find_texture_sets(textures)}
    for entry in labels.values():
        assert entry["textures"]["props"][0] in names  # the table top's set is recorded
        assert "world" not in entry
    # A pure blue world light tints the whole room blue against the white one of the same frames.
    for i in range(2):
        ratio_hdri, ratio_base = (rgb[i, ..., 2].mean() / rgb[i, ..., 0].mean() for rgb in (hdri, base))
        assert ratio_hdri > 1.3 * ratio_base, (ratio_hdri, ratio_base)
    labels = json.loads((hdri_out / "train_pbr/000000/synthgen_labels.json").read_text())
    assert all(e["world"]["hdri"] == "blue.hdr" and "textures" not in e for e in labels.values())
