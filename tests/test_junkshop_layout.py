"""The procedural junk-shop interior (pure numpy/trimesh, no Blender): determinism, containment,
no interpenetration, resting clutter and free space on the table tops."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from synthgen.blender_scenes.junkshop import junkshop_layout
from synthgen.generate.props import prop_mesh, props_mesh

ROOM = (6000.0, 5000.0, 3000.0)
FREE_PATCH = (300.0, 250.0)


@pytest.fixture(scope="module")
def layout():
    """The default shop for one seed, built once."""
    return junkshop_layout(3, room_size_mm=ROOM)


@pytest.fixture(scope="module")
def bounds(layout):
    """World AABBs ``[lo(3), hi(3)]`` of every prop's actual triangles, as an (N, 6) array."""
    return np.array([np.concatenate(prop_mesh(p).bounds) for p in layout.props])


def _roles(layout) -> np.ndarray:
    return np.array([p.role for p in layout.props])


def _table_tops(layout) -> list:
    """Furniture boxes away from the walls whose top is at table height and big enough to be a table top."""
    half = np.array(ROOM[:2]) / 2 - 200
    return [p for p in layout.props if p.role == "furniture" and p.shape == "box"
            and 650 < p.t[2] + p.scale[2] / 2 < 850 and p.scale[0] * p.scale[1] > 5e5
            and np.all(np.abs(p.t[:2]) + np.asarray(p.scale[:2]) / 2 < half)]


def test_same_seed_same_layout_other_seed_different():
    a, b, c = (junkshop_layout(s, clutter=60) for s in (5, 5, 6))
    assert [p.to_dict() for p in a.props] == [p.to_dict() for p in b.props]
    assert a.lights == b.lights and a.world_strength == b.world_strength
    assert (a.room_min, a.room_max) == (b.room_min, b.room_max)
    assert [p.to_dict() for p in c.props] != [p.to_dict() for p in a.props]


def test_contents_lights_and_budget(layout):
    roles = _roles(layout)
    assert (roles == "scene").sum() == 6  # floor, ceiling, four walls
    assert (roles == "clutter").sum() >= 150
    assert (roles == "furniture").sum() >= 40
    assert 2 <= len(_table_tops(layout)) <= 4
    assert 2 <= len(layout.lights) <= 4 and (roles == "lamp").sum() >= len(layout.lights)
    for light in layout.lights:
        assert light.kind in ("point", "area") and 100 <= light.energy <= 1000
        assert light.color[0] >= light.color[1] >= light.color[2]  # warm
        assert 0 < light.position[2] < ROOM[2]
    assert 0.05 <= layout.world_strength <= 0.2
    assert any(p.emission > 0 for p in layout.props if p.role == "lamp")
    assert len(props_mesh(layout.props).faces) < 300_000
    lo, hi = np.array(layout.room_min), np.array(layout.room_max)
    assert np.all(lo > [-ROOM[0] / 2, -ROOM[1] / 2, 0]) and np.all(hi < [ROOM[0] / 2, ROOM[1] / 2, ROOM[2]])


@pytest.mark.parametrize("room, clutter", [(ROOM, None), ((4000.0, 3500.0, 2700.0), 40)])
def test_everything_but_the_shell_is_inside_the_room(layout, bounds, room, clutter):
    if clutter is not None:
        layout = junkshop_layout(1, room_size_mm=room, clutter=clutter)
        bounds = np.array([np.concatenate(prop_mesh(p).bounds) for p in layout.props])
        assert (_roles(layout) == "clutter").sum() >= clutter
    inner = _roles(layout) != "scene"
    half = np.array([room[0] / 2, room[1] / 2])
    assert np.all(bounds[inner, :2] >= -half - 1e-6) and np.all(bounds[inner, 3:5] <= half + 1e-6)
    assert np.all(bounds[inner, 2] >= -1e-6) and np.all(bounds[inner, 5] <= room[2] + 1e-6)


def test_clutter_interpenetrates_nothing(layout, bounds):
    """Disjoint (or only touching) bounding boxes of the actual triangles: no clutter mesh can intersect another prop."""
    roles = _roles(layout)
    clutter, others = np.flatnonzero(roles == "clutter"), np.flatnonzero(roles != "scene")
    a, b = bounds[clutter][:, None], bounds[others][None]
    overlap = np.minimum(a[..., 3:], b[..., 3:]) - np.maximum(a[..., :3], b[..., :3])
    clash = np.all(overlap > 0.01, axis=-1) & (clutter[:, None] != others[None])
    pairs = [(layout.props[clutter[i]].shape, layout.props[others[j]].shape) for i, j in np.argwhere(clash)[:5]]
    assert not clash.any(), pairs


def test_clutter_rests_on_a_support_top(layout, bounds):
    """Each clutter prop's lowest point lies on the top of a prop below it (floor top is z=0): no floating, no sinking."""
    for i in np.flatnonzero(_roles(layout) == "clutter"):
        lo, hi = bounds[i, :3], bounds[i, 3:]
        under = np.all(np.minimum(hi[:2], bounds[:, 3:5]) - np.maximum(lo[:2], bounds[:, :2]) > 0.5, axis=1)
        under[i] = False
        assert np.any(np.abs(bounds[under, 5] - lo[2]) < 0.5), (i, layout.props[i].shape, lo[2])


def _free_patch_centres(layout, top, step=100.0) -> int:
    """How many grid points of ``top`` have a FREE_PATCH rectangle (long side along the table) that downward
    rays find flat, facing up, at the table height and free of clutter."""
    b = np.concatenate(prop_mesh(top).bounds)
    near = [p for p in layout.props if p.role in ("furniture", "clutter")
            and np.all(prop_mesh(p).bounds[0, :2] < b[3:5] + 50) and np.all(prop_mesh(p).bounds[1, :2] > b[:2] - 50)]
    rays = trimesh.ray.ray_triangle.RayMeshIntersector(props_mesh(near))
    long_x = b[3] - b[0] >= b[4] - b[1]
    px, py = FREE_PATCH if long_x else FREE_PATCH[::-1]
    cx, cy = np.meshgrid(np.arange(b[0] + px / 2, b[3] - px / 2 + 1e-6, step),
                         np.arange(b[1] + py / 2, b[4] - py / 2 + 1e-6, step), indexing="ij")
    centres = np.stack([cx.ravel(), cy.ravel()], 1)
    ox, oy = np.meshgrid(np.linspace(-px / 2, px / 2, 6), np.linspace(-py / 2, py / 2, 5), indexing="ij")
    offs = np.stack([ox.ravel(), oy.ravel()], 1)
    xy = (centres[:, None] + offs[None]).reshape(-1, 2)
    origins = np.column_stack([xy, np.full(len(xy), 1500.0)])
    tri, idx, loc = rays.intersects_id(origins, np.tile([0.0, 0.0, -1.0], (len(xy), 1)),
                                       multiple_hits=False, return_locations=True)
    good = np.zeros(len(xy), bool)
    good[idx] = (np.abs(loc[:, 2] - b[5]) < 0.5) & (props_mesh(near).face_normals[tri, 2] > 0.999)
    return int(good.reshape(len(centres), -1).all(1).sum())


def test_table_tops_keep_free_flat_space_for_targets(layout):
    counts = [_free_patch_centres(layout, top) for top in _table_tops(layout)]
    assert min(counts) >= 1 and sum(counts) >= 6, counts
    # ... and clutter does use the table edges.
    tops = _table_tops(layout)
    on_tables = [p for p in layout.props if p.role == "clutter" and any(
        abs(prop_mesh(p).bounds[0, 2] - (t.t[2] + t.scale[2] / 2)) < 0.5 for t in tops)]
    assert len(on_tables) >= len(tops)
