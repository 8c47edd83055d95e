"""Scene kind ``junkshop``: targets on the shelves and tables of procedural "Junk Shop" interiors.

The interior is a cluttered shop room of shelves, tables, crates and small junk (:func:`junkshop_layout`);
``scene.layouts`` of them (seeds ``layout_seed``, ``layout_seed + 1``...) are built once, in the parent,
for planning (:class:`Junkshop`), and travel to the workers in their setup message, which build them in
Blender once each (builder ``layouts``). Frames are planned by
:class:`synthgen.blender_scenes.interior.ProceduralInteriorPlanner`.

A deterministic stand-in for Blender's "Junk Shop" demo scene (thesis §5.4), built as a
:class:`synthgen.generate.props.SceneLayout`. Pure Python/numpy (no bpy): the Blender layer builds the props'
triangles like any other props, and the planner can ray cast the same geometry to find upward-facing
support surfaces for the targets.

Units are mm, world z up. The room interior spans x in [-W/2, W/2], y in [-D/2, D/2], z in [0, H].
Prop roles:

* ``"scene"``: the room shell (floor, four walls, ceiling), thin boxes just outside the interior;
* ``"furniture"``: shelf units along the walls, a counter, 2-4 tables and floor crates, all
  axis-aligned boxes whose flat tops are support surfaces;
* ``"clutter"``: small objects (30-300 mm) resting on shelf boards, table edges, the counter, crates,
  the floor and on each other; the middle of every table top and a patch of many shelf boards is kept
  free for targets;
* ``"lamp"``: ceiling lamps (an emissive shade or panel), each with a point or area light in
  ``layout.lights``.

Example::

    layout = junkshop_layout(seed=3)
    mesh = props_mesh(layout.props)      # ~40-55k triangles in world mm
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from synthgen.geometry import rotation_about_axis
from synthgen.generate.planning import make_environment
from synthgen.generate.props import Prop, SceneLayout, prop_local_mesh, random_material
from synthgen.generate.lights import LightSpec
from synthgen.blender_scenes.interior import ProceduralInteriorPlanner
from synthgen.blender_scenes.kind import SceneKind

WALL_MM = 100.0  # thickness of the floor, walls and ceiling boxes
GAP_MM = 3.0  # minimum horizontal gap between a clutter object and anything else
TABLE_FREE_MM = (440.0, 380.0)  # smallest clutter-free patch kept in the middle of each table top
_RX90 = rotation_about_axis([1.0, 0.0, 0.0], np.pi / 2)


# ---------------------------------------------------------------------------------------------------
# Small geometry helpers


def _yaw(angle: float) -> np.ndarray:
    """Rotation about world z. Example: ``_yaw(np.pi / 2)``."""
    return rotation_about_axis([0.0, 0.0, 1.0], float(angle))


def _vertices(prop: Prop) -> np.ndarray:
    """World-frame vertices of a primitive prop. Example: ``_vertices(p).min(0)``."""
    V, _ = prop_local_mesh(prop)
    return V @ np.asarray(prop.R, float).T + np.asarray(prop.t, float)


def _aabb(prop: Prop) -> np.ndarray:
    """Axis-aligned bounds ``[xmin, ymin, zmin, xmax, ymax, zmax]`` of a prop. Example: ``_aabb(p)[5]``."""
    V = _vertices(prop)
    return np.concatenate([V.min(0), V.max(0)])


def _rest(prop: Prop, z: float) -> Prop:
    """Shift ``prop`` vertically so its lowest vertex is at ``z`` (in place). Example: ``_rest(p, 0.0)``."""
    prop.t[2] = float(prop.t[2] + z - _vertices(prop)[:, 2].min())
    return prop


def _box(center, size, role: str, mat: dict) -> Prop:
    """An axis-aligned box prop. Example: ``_box([0, 0, 5], [10, 10, 10], "furniture", _wood(rng))``."""
    return Prop("box", scale=[float(v) for v in size], t=[float(v) for v in center], role=role, **mat)


def _box_z(x, y, z0, z1, sx, sy, role: str, mat: dict) -> Prop:
    """Axis-aligned box spanning heights ``z0..z1`` centred on (x, y). Example: ``_box_z(0, 0, 0, 700, 50, 50, ...)``."""
    return _box([x, y, (z0 + z1) / 2], [sx, sy, z1 - z0], role, mat)


class _Occupancy:
    """World AABBs of everything placed so far, for overlap tests."""

    def __init__(self):
        self.boxes = np.zeros((0, 6))

    def add(self, aabb: np.ndarray) -> None:
        """Record one AABB. Example: ``occ.add(_aabb(p))``."""
        self.boxes = np.vstack([self.boxes, aabb])

    def hits(self, aabb: np.ndarray, margin_xy: float = 0.0, tol: float = 1e-3) -> bool:
        """True when ``aabb`` grown by ``margin_xy`` overlaps a recorded box by more than ``tol`` on every axis.

        Example: ``occ.hits(_aabb(p), GAP_MM)``.
        """
        grow = np.array([margin_xy, margin_xy, 0.0])
        lo, hi = aabb[:3] - grow, aabb[3:] + grow
        overlap = np.minimum(hi, self.boxes[:, 3:]) - np.maximum(lo, self.boxes[:, :3])
        return bool(np.any(np.all(overlap > tol, axis=1)))


@dataclass
class _Surface:
    """A flat upward face clutter may rest on: a rectangle (centre, half sizes, yaw) at height ``z``."""

    center: np.ndarray
    half: np.ndarray
    z: float
    max_h: float
    kind: str
    weight: float
    yaw: float = 0.0
    keepout: np.ndarray | None = None  # world xy rect [xmin, ymin, xmax, ymax] kept free of clutter


def _surface_from_box(prop: Prop, max_h: float, kind: str, density: float, keepout=None) -> _Surface:
    """The top face of an axis-aligned box prop as a support surface.

    Example: ``_surface_from_box(top, 300, "table", 0.7)``.
    """
    b = _aabb(prop)
    half = (b[3:5] - b[:2]) / 2
    return _Surface(center=(b[:2] + b[3:5]) / 2, half=half, z=float(b[5]), max_h=max_h, kind=kind,
                    weight=density * float(4 * half.prod()) * 1e-6, keepout=keepout)


# ---------------------------------------------------------------------------------------------------
# Materials


def _wood(rng: np.random.Generator, tone: float | None = None) -> dict:
    """A wood-like material (stripes or noise in two browns). Example: ``Prop("box", **_wood(rng))``."""
    tone = rng.uniform(0.55, 1.35) if tone is None else tone
    base = np.clip(np.array([0.42, 0.26, 0.14]) * tone + rng.uniform(-0.04, 0.04, 3), 0.02, 1.0)
    return {"color": base.tolist(), "color2": (base * rng.uniform(0.5, 0.75)).tolist(),
            "pattern": "stripes" if rng.uniform() < 0.6 else "noise", "pattern_scale": float(rng.uniform(6, 20)),
            "roughness": float(rng.uniform(0.45, 0.8)), "metallic": 0.0}


def _plaster(rng: np.random.Generator) -> dict:
    """A pale, slightly mottled wall paint. Example: ``_plaster(rng)["pattern"]  # 'noise'``."""
    base = np.clip(rng.uniform(0.62, 0.85) + rng.uniform(-0.08, 0.08, 3), 0, 1)
    return {"color": base.tolist(), "color2": (base * 0.85).tolist(), "pattern": "noise",
            "pattern_scale": float(rng.uniform(15, 40)), "roughness": 0.9, "metallic": 0.0}


def _metal(rng: np.random.Generator) -> dict:
    """Painted or bare metal for shelf racks and lamp shades. Example: ``_metal(rng)["metallic"]``."""
    grey = rng.uniform(0.25, 0.6)
    base = np.clip(grey + rng.uniform(-0.05, 0.05, 3), 0, 1)
    return {"color": base.tolist(), "color2": (base * 0.7).tolist(), "pattern": "plain",
            "pattern_scale": 10.0, "roughness": float(rng.uniform(0.3, 0.6)), "metallic": 1.0}


def _paint(rng: np.random.Generator) -> dict:
    """A muted painted colour (counters, crates, cabinets). Example: ``_paint(rng)["color"]``."""
    base = np.clip(np.array([0.45, 0.4, 0.32]) * 0.5 + rng.uniform(0.0, 0.5, 3) * 0.6, 0, 1)
    return {"color": base.tolist(), "color2": (base * 0.8).tolist(), "pattern": "noise",
            "pattern_scale": float(rng.uniform(5, 15)), "roughness": float(rng.uniform(0.5, 0.85)), "metallic": 0.0}


def _junk(rng: np.random.Generator) -> dict:
    """A random clutter material, colours pulled toward a dusty brown-grey. Example: ``_junk(rng)``."""
    mat = random_material(rng)
    dust = np.array([0.42, 0.36, 0.3])
    k = rng.uniform(0.0, 0.5)
    for key in ("color", "color2"):
        mat[key] = (np.asarray(mat[key]) * (1 - k) + dust * k).tolist()
    return mat


# ---------------------------------------------------------------------------------------------------
# Room shell, furniture and lamps


def _room_shell(rng: np.random.Generator, W: float, D: float, H: float) -> list:
    """Floor, four walls and ceiling as thin boxes just outside the interior.

    Example: ``_room_shell(rng, 6e3, 5e3, 3e3)``.
    """
    T, wall, floor = WALL_MM, _plaster(rng), _wood(rng, tone=rng.uniform(0.6, 1.0))
    floor.update(pattern="stripes", pattern_scale=float(W / rng.uniform(120, 220)))
    ceiling = dict(_plaster(rng), color=[0.8, 0.78, 0.74])
    return [
        _box([0, 0, -T / 2], [W + 2 * T, D + 2 * T, T], "scene", floor),
        _box([0, 0, H + T / 2], [W + 2 * T, D + 2 * T, T], "scene", ceiling),
        _box([-(W + T) / 2, 0, H / 2], [T, D, H], "scene", wall),
        _box([(W + T) / 2, 0, H / 2], [T, D, H], "scene", wall),
        _box([0, -(D + T) / 2, H / 2], [W + 2 * T, T, H], "scene", wall),
        _box([0, (D + T) / 2, H / 2], [W + 2 * T, T, H], "scene", wall),
    ]


def _wall_box(wall: str, half_xy, s: float, d0: float, d1: float, z0: float, z1: float, len_s: float,
              mat: dict, role: str = "furniture") -> Prop:
    """A box against ``wall`` ("N", "S", "E", "W"): ``s`` along the wall, depth ``d0..d1`` out of it, heights ``z0..z1``.

    Example: ``_wall_box("N", (3000, 2500), 0, 0, 400, 0, 2000, 1200, _wood(rng))``.
    """
    Hx, Hy = half_xy
    d = (d0 + d1) / 2
    x, y = {"N": (s, Hy - d), "S": (s, -Hy + d), "W": (-Hx + d, s), "E": (Hx - d, s)}[wall]
    sx, sy = (len_s, d1 - d0) if wall in "NS" else (d1 - d0, len_s)
    return _box_z(x, y, z0, z1, sx, sy, role, mat)


def _shelf_unit(rng: np.random.Generator, wall: str, half_xy, s: float, width: float, H: float):
    """A shelf unit against ``wall``: back, two side panels, a plinth and 3-5 boards. Returns (props, surfaces).

    Example: ``props, surfaces = _shelf_unit(rng, "N", (3000, 2500), 0.0, 1200.0, 3000.0)``.
    """
    depth, height = rng.uniform(300, 450), min(rng.uniform(1700, 2400), H - 350)
    tp, tb, plinth = rng.uniform(18, 25), rng.uniform(18, 25), rng.uniform(70, 130)
    mat = _wood(rng) if rng.uniform() < 0.65 else _metal(rng)
    box = lambda ds, dd, z0, z1, ls, m=mat: _wall_box(wall, half_xy, s + ds, dd[0], dd[1], z0, z1, ls, m)  # noqa: E731
    inner = width - 2 * tp
    props = [box(0, (0, 10), 0, height, width, dict(mat, color=(np.asarray(mat["color"]) * 0.7).tolist())),
             box(-(width - tp) / 2, (10, depth), 0, height, tp), box((width - tp) / 2, (10, depth), 0, height, tp),
             box(0, (10, depth), 0, plinth, inner)]
    n = int(rng.integers(3, 6))
    tops = np.linspace(plinth, height, n + 1)  # top of the plinth, then n boards, the last one at the top
    surfaces = [_board_surface(rng, props[-1], tops[1] - tb - tops[0] - 10, inner)]
    for i, z_top in enumerate(tops[1:]):
        props.append(box(0, (10, depth), z_top - tb, z_top, inner))
        room = (tops[i + 2] - tb - z_top - 10) if i + 2 <= n else min(320.0, H - z_top - 150)
        surfaces.append(_board_surface(rng, props[-1], room, inner))
    return props, surfaces


def _board_surface(rng: np.random.Generator, board: Prop, max_h: float, inner: float) -> _Surface:
    """A shelf board's top as a surface; 60% of boards keep a 380 mm patch free for targets.

    Example: ``_board_surface(rng, board, 350.0, 1150.0)``.
    """
    density = rng.choice([0.15, 1.0, 3.0], p=[0.25, 0.35, 0.4])
    surf = _surface_from_box(board, max_h, "shelf", density)
    along = 0 if board.scale[0] >= board.scale[1] else 1
    if rng.uniform() < 0.6 and inner > 600:
        c, h = surf.center.copy(), surf.half.copy()
        c[along] += rng.uniform(-1, 1) * (inner / 2 - 190)
        h[along] = 190.0
        surf.keepout = np.concatenate([c - h, c + h])
    if along == 1:  # the surface frame's x runs along the board (books line up along it)
        surf.yaw, surf.half = np.pi / 2, surf.half[::-1].copy()
    return surf


def _cabinet(rng: np.random.Generator, wall: str, half_xy, s: float, width: float, H: float):
    """A low closed cabinet against ``wall`` (body, two doors, a wooden top). Returns (props, surfaces).

    Example: ``_cabinet(rng, "E", (3000, 2500), 0.0, 1000.0, 3000.0)``.
    """
    depth, height, paint = rng.uniform(400, 550), rng.uniform(800, 1100), _paint(rng)
    door = dict(paint, color=(np.asarray(paint["color"]) * 0.85).tolist())
    props = [_wall_box(wall, half_xy, s, 0, depth - 20, 0, height - 30, width - 20, paint),
             _wall_box(wall, half_xy, s, 0, depth, height - 30, height, width, _wood(rng, tone=0.7))]
    for side in (-1, 1):
        props.append(_wall_box(wall, half_xy, s + side * (width - 20) / 4, depth - 20, depth - 5, 60, height - 50,
                               (width - 20) / 2 - 6, door))
    surf = _board_surface(rng, props[1], min(400.0, H - height - 100), width)
    return props, [surf]


def _wall_frames(rng: np.random.Generator, W: float, D: float, occ: _Occupancy, n: int) -> list:
    """Up to ``n`` framed pictures and signs hung on free wall space. Example: ``_wall_frames(rng, 6e3, 5e3, occ, 6)``."""
    props = []
    for _ in range(n * 10):
        if len(props) >= n:
            break
        wall = str(rng.choice(["N", "S", "E", "W"]))
        L = W if wall in "NS" else D
        w, h, z = rng.uniform(300, 900), rng.uniform(250, 700), rng.uniform(1300, 2100)
        s = rng.uniform(-L / 2 + w / 2 + 50, L / 2 - w / 2 - 50)
        frame = _wall_box(wall, (W / 2, D / 2), s, 0, rng.uniform(15, 35), z - h / 2, z + h / 2, w,
                          dict(_junk(rng), pattern=str(rng.choice(["checker", "noise", "stripes"]))))
        if occ.hits(_aabb(frame), 60.0):
            continue
        occ.add(_aabb(frame))
        props.append(frame)
    return props


def _counter(rng: np.random.Generator, wall: str, half_xy, s: float, length: float):
    """A shop counter against ``wall`` (painted body, wooden top with a free patch). Returns (props, surfaces).

    Example: ``_counter(rng, "S", (3000, 2500), 0.0, 2000.0)``.
    """
    depth, height = rng.uniform(550, 700), rng.uniform(900, 1000)
    body = _wall_box(wall, half_xy, s, 0, depth - 40, 0, height - 40, length - 60, _paint(rng))
    top = _wall_box(wall, half_xy, s, 0, depth, height - 40, height, length, _wood(rng, tone=0.8))
    surf = _surface_from_box(top, 350.0, "counter", 0.7)
    along = 0 if wall in "NS" else 1
    c, h = surf.center.copy(), surf.half.copy()
    c[along] += rng.uniform(-1, 1) * (length / 2 - 300)
    h[along] = 260.0
    surf.keepout = np.concatenate([c - h, c + h])
    return [body, top], [surf]


def _wall_furniture(rng: np.random.Generator, W: float, D: float, H: float, occ: _Occupancy):
    """Shelf units and cabinets along the walls and one counter. Returns (props, surfaces).

    Example: ``props, surfaces = _wall_furniture(rng, 6000, 5000, 3000, _Occupancy())``.
    """
    half_xy, props, surfaces = (W / 2, D / 2), [], []
    counter_wall = str(rng.choice(["S", "E", "W"]))
    for wall, fill in (("N", 0.95), ("E", 0.85), ("W", 0.85), ("S", 0.5)):
        L = W if wall in "NS" else D
        cursor = -L / 2 + rng.uniform(0, 250)
        if wall == counter_wall:
            length = rng.uniform(1600, min(2600, L - 1200))
            items = [_counter(rng, wall, half_xy, rng.uniform(-1, 1) * (L - length) / 2 * 0.6, length)]
        else:
            items = []
        while cursor < L / 2:
            width = rng.uniform(800, 1500)
            if cursor + width <= L / 2 and rng.uniform() < fill:
                build = _shelf_unit if rng.uniform() < 0.7 else _cabinet
                items.append(build(rng, wall, half_xy, cursor + width / 2, width, H))
            cursor += width + rng.uniform(30, 350)
        for item_props, item_surfaces in items:
            boxes = [_aabb(p) for p in item_props]
            if any(occ.hits(b, 20.0) for b in boxes):
                continue
            for b in boxes:
                occ.add(b)
            props += item_props
            surfaces += item_surfaces
    return props, surfaces


def _table(rng: np.random.Generator, x: float, y: float, L: float, Wd: float, rotated: bool):
    """A table (top + 4 legs) centred at (x, y); the middle of its top is kept free. Returns (props, surface).

    Example: ``props, surf = _table(rng, 0, 0, 1400, 800, False)``.
    """
    height, thick, leg = rng.uniform(720, 800), rng.uniform(30, 45), rng.uniform(45, 70)
    sx, sy = (Wd, L) if rotated else (L, Wd)
    mat = _wood(rng)
    props = [_box_z(x, y, height - thick, height, sx, sy, "furniture", mat)]
    for ix in (-1, 1):
        for iy in (-1, 1):
            lx, ly = x + ix * (sx / 2 - leg / 2 - 40), y + iy * (sy / 2 - leg / 2 - 40)
            props.append(_box_z(lx, ly, 0, height - thick, leg, leg, "furniture", mat))
    free = np.maximum([0.2 * sx, 0.2 * sy], np.array(TABLE_FREE_MM if sx >= sy else TABLE_FREE_MM[::-1]) / 2)
    keepout = np.array([x - free[0], y - free[1], x + free[0], y + free[1]])
    return props, _surface_from_box(props[0], 350.0, "table", 0.9, keepout)


def _tables(rng: np.random.Generator, W: float, D: float, occ: _Occupancy):
    """2-4 tables in the free floor, with walkways between them and the wall furniture. Returns (props, surfaces).

    Example: ``props, surfaces = _tables(rng, 6000, 5000, occ)``.
    """
    want, props, surfaces = int(rng.integers(2, 5)), [], []
    for attempt in range(400):
        if len(surfaces) == want:
            break
        clearance = (650.0, 450.0, 250.0)[min(attempt // 150, 2)]
        L, Wd, rotated = rng.uniform(1000, 1600), rng.uniform(650, 900), bool(rng.uniform() < 0.5)
        hx, hy = (Wd / 2, L / 2) if rotated else (L / 2, Wd / 2)
        x, y = rng.uniform(-W / 2 + hx + 300, W / 2 - hx - 300), rng.uniform(-D / 2 + hy + 300, D / 2 - hy - 300)
        if occ.hits(np.array([x - hx, y - hy, 0, x + hx, y + hy, 1000]), clearance):
            continue
        t_props, surf = _table(rng, x, y, L, Wd, rotated)
        occ.add(np.array([x - hx, y - hy, 0.0, x + hx, y + hy, surf.z]))  # the whole table: nothing goes under it
        props += t_props
        surfaces.append(surf)
    return props, surfaces


def _crates(rng: np.random.Generator, W: float, D: float, occ: _Occupancy):
    """3-8 wooden crates on the floor, some with a second crate on top. Returns (props, surfaces).

    Example: ``props, surfaces = _crates(rng, 6000, 5000, occ)``.
    """
    props, surfaces, want = [], [], int(rng.integers(3, 9))
    for _ in range(60):
        if len(surfaces) >= want:
            break
        size = rng.uniform([300, 300, 250], [600, 600, 450])
        x, y = rng.uniform(-(np.array([W, D]) - size[:2]) / 2, (np.array([W, D]) - size[:2]) / 2)
        crate = _box([x, y, size[2] / 2], size, "furniture", _wood(rng, tone=rng.uniform(0.9, 1.5)))
        if occ.hits(_aabb(crate), 120.0):
            continue
        stack = [crate]
        if rng.uniform() < 0.35:
            top = size * rng.uniform(0.6, 0.9, 3)
            off = (size[:2] - top[:2]) / 2 * rng.uniform(-1, 1, 2)
            stack.append(_box([x + off[0], y + off[1], size[2] + top[2] / 2], top, "furniture",
                              _wood(rng, tone=rng.uniform(0.9, 1.5))))
        for p in stack:
            occ.add(_aabb(p))
        props += stack
        surfaces.append(_surface_from_box(stack[-1], 300.0, "crate", 0.6))
    return props, surfaces


def _lamps(rng: np.random.Generator, W: float, D: float, H: float):
    """2-4 ceiling lamps (pendant cone shades with point lights, or light panels with area lights).

    Returns (props, lights). Example: ``props, lights = _lamps(rng, 6000, 5000, 3000)``.
    """
    n = int(rng.integers(2, 5))
    xs = (np.arange(n) + 0.5) / n * (W - 1600) - (W - 1600) / 2 + rng.uniform(-200, 200, n)
    ys = rng.uniform(-D / 4, D / 4, n)
    props, lights = [], []
    for x, y in zip(xs, ys):
        warm = np.array([1.0, rng.uniform(0.62, 0.8), rng.uniform(0.35, 0.55)])
        if rng.uniform() < 0.7:
            drop, dia, tall = rng.uniform(500, 900), rng.uniform(280, 450), rng.uniform(180, 280)
            z_base = H - drop - tall
            props.append(_box_z(x, y, z_base + tall, H, 8, 8, "lamp", _metal(rng)))
            props.append(Prop("cone", scale=[dia, dia, tall], t=[float(x), float(y), float(z_base + tall / 2)],
                              role="lamp", **dict(_metal(rng), color=warm.tolist(), metallic=0.0,
                                                  emission=float(rng.uniform(2, 6)))))
            pos, kind, size = [float(x), float(y), float(z_base - 60)], "point", 40.0
        else:
            side = rng.uniform(500, 800)
            props.append(_box_z(x, y, H - 25, H, side, side, "lamp",
                                dict(_plaster(rng), color=warm.tolist(), emission=float(rng.uniform(8, 15)))))
            pos, kind, size = [float(x), float(y), float(H - 40)], "area", float(side)
        lights.append(LightSpec(position=pos, energy=float(rng.uniform(150, 350)), color=warm.tolist(),
                                kind=kind, size=size, aim=[pos[0], pos[1], 0.0] if kind == "area" else None))
    return props, lights


# ---------------------------------------------------------------------------------------------------
# Clutter


def _primitive(rng: np.random.Generator, size: float, hmax: float) -> list:
    """One clutter primitive in a stable pose: boxes, upright or lying cylinders, spheres, upright cones, flat tori.

    Example: ``_primitive(rng, 120.0, 300.0)``.
    """
    shape = str(rng.choice(["box", "cylinder", "sphere", "cone", "torus"], p=[0.34, 0.28, 0.12, 0.12, 0.14]))
    a = rng.uniform(0.3, 1.0, 3)
    a /= a.max()
    scale, R = size * a, np.eye(3)
    if shape == "cylinder":
        scale[1] = scale[0]
        if rng.uniform() < 0.3:
            scale[2] = max(scale[2], scale[0])
            R = _RX90
    elif shape == "cone":
        scale[1] = scale[0]
    elif shape == "sphere":
        scale[:] = size
    elif shape == "torus":
        scale = np.array([size, size, size * rng.uniform(0.6, 1.6)])
    p = Prop(shape, scale=scale.tolist(), R=R.tolist(), role="clutter", **_junk(rng))
    height = np.ptp(_vertices(p)[:, 2])
    if height > hmax:
        p.scale = (np.asarray(p.scale) * hmax / height).tolist()
    return [_rest(p, 0.0)]


def _bottle(rng: np.random.Generator, hmax: float) -> list:
    """A bottle (body + neck + cap cylinders) standing upright. Example: ``_bottle(rng, 300.0)``."""
    d, h = rng.uniform(50, 110), rng.uniform(120, 260)
    neck_d, neck_h, cap_h = d * rng.uniform(0.3, 0.45), h * rng.uniform(0.25, 0.4), rng.uniform(8, 16)
    k = min(1.0, hmax / (h + neck_h + cap_h))
    glass = {"color": (rng.uniform(0.05, 0.5, 3) * [0.6, 1.0, 0.6]).tolist(), "roughness": float(rng.uniform(0.05, 0.3))}
    body = Prop("cylinder", scale=[d * k, d * k, h * k], t=[0, 0, h * k / 2], role="clutter", **glass)
    neck = Prop("cylinder", scale=[neck_d * k, neck_d * k, neck_h * k], t=[0, 0, (h + neck_h / 2) * k],
                role="clutter", **glass)
    cap = Prop("cylinder", scale=[neck_d * k * 1.1, neck_d * k * 1.1, cap_h * k], t=[0, 0, (h + neck_h + cap_h / 2) * k],
               role="clutter", **_metal(rng))
    return [body, neck, cap]


def _jar(rng: np.random.Generator, hmax: float) -> list:
    """A jar or tin: a cylinder body with a slightly wider lid. Example: ``_jar(rng, 200.0)``."""
    d, h, lid = rng.uniform(60, 150), min(rng.uniform(60, 200), hmax - 25), rng.uniform(10, 22)
    if h < 30:
        return []
    body = Prop("cylinder", scale=[d, d, h], t=[0, 0, h / 2], role="clutter", **_junk(rng))
    top = Prop("cylinder", scale=[d * 1.04, d * 1.04, lid], t=[0, 0, h + lid / 2], role="clutter", **_metal(rng))
    return [body, top]


def _stack(rng: np.random.Generator, hmax: float, plates: bool) -> list:
    """A pile of 2-5 flat boxes (magazines, boxes) or 3-8 plates, each resting on the one below.

    Example: ``_stack(rng, 300.0, plates=False)``.
    """
    n = int(rng.integers(3, 9) if plates else rng.integers(2, 6))
    if plates:
        d, mat = rng.uniform(150, 260), _junk(rng)
        dims = [np.array([d, d, rng.uniform(8, 16)])] * n
    else:
        dims = [rng.uniform([120, 90, 15], [320, 240, 90])]
        for _ in range(n - 1):
            dims.append(dims[-1] * rng.uniform([0.7, 0.7, 0.5], [1.0, 1.0, 1.2]))
    parts, z, xy = [], 0.0, np.zeros(2)
    for dim in dims:
        if z + dim[2] > hmax:
            break
        if parts:
            xy = xy + (np.asarray(parts[-1].scale[:2]) - dim[:2]) / 2 * rng.uniform(-0.8, 0.8, 2)
        m = mat if plates else _junk(rng)
        parts.append(Prop("cylinder" if plates else "box", scale=dim.tolist(), t=[xy[0], xy[1], z + dim[2] / 2],
                          role="clutter", **m))
        z += dim[2]
    return parts


def _books(rng: np.random.Generator, hmax: float, depth_max: float) -> list:
    """A row of 3-12 upright books along the item's x axis, 0.5-2 mm apart. Example: ``_books(rng, 300, 280)``."""
    n = int(rng.integers(3, 13))
    thick = rng.uniform(15, 50, n)
    height = rng.uniform(140, max(150, min(300, hmax)), n)
    height = np.minimum(height, hmax)
    depth = rng.uniform(100, max(110, min(230, depth_max)))
    x = np.cumsum(thick + rng.uniform(0.5, 2.0, n)) - thick / 2
    x -= (x[-1] + thick[-1] / 2) / 2
    parts = []
    for xi, th, hi in zip(x, thick, height):
        col = np.clip(rng.uniform(0.05, 0.6, 3) + rng.uniform(0, 0.2), 0, 1)
        parts.append(Prop("box", scale=[th, depth, hi], t=[xi, 0, hi / 2], role="clutter", color=col.tolist(),
                          color2=(col * 0.6).tolist(), roughness=float(rng.uniform(0.4, 0.9))))
    return parts


def _clutter_item(rng: np.random.Generator, surf: _Surface) -> tuple[list, str]:
    """Parts (in the item's frame, bottom at z=0) of one clutter item suited to ``surf``, and its kind.

    Example: ``parts, kind = _clutter_item(rng, surface)``.
    """
    hmax = min(300.0, surf.max_h)
    kinds, p = ["primitive", "bottle", "jar", "stack", "plates", "books"], {
        "shelf": [0.36, 0.12, 0.1, 0.06, 0.04, 0.32], "floor": [0.6, 0.05, 0.05, 0.3, 0.0, 0.0],
    }.get(surf.kind, [0.5, 0.15, 0.13, 0.1, 0.12, 0.0])
    kind = str(rng.choice(kinds, p=p))
    if kind == "bottle":
        return _bottle(rng, hmax), kind
    if kind == "jar":
        return _jar(rng, hmax), kind
    if kind in ("stack", "plates"):
        return _stack(rng, hmax, kind == "plates"), kind
    if kind == "books":
        return _books(rng, hmax, 2 * min(surf.half) - 10), kind
    big = 300.0 if surf.kind == "floor" else 220.0
    return _primitive(rng, float(rng.uniform(35, big)), hmax), kind


def _pose_item(parts: list, yaw: float, xyz) -> list:
    """Copies of ``parts`` rotated by ``yaw`` about z and translated by ``xyz``.

    Example: ``_pose_item(parts, 0.3, [0, 0, 750])``.
    """
    Rz, out = _yaw(yaw), []
    for p in parts:  # a copy whose lists are its own (asdict's deep copy was most of a layout's time)
        out.append(replace(p, R=(Rz @ np.asarray(p.R)).tolist(),
                           t=(Rz @ np.asarray(p.t, float) + np.asarray(xyz, float)).tolist(),
                           scale=list(p.scale), color=list(p.color), color2=list(p.color2)))
    return out


def _try_place(rng: np.random.Generator, surf: _Surface, parts: list, yaw: float, occ: _Occupancy):
    """Place ``parts`` at a random spot of ``surf`` fully on it, outside its keep-out and clear of ``occ``.

    Returns the posed props or None. Example: ``_try_place(rng, surf, parts, 0.0, occ)``.
    """
    V = np.vstack([_vertices(p) for p in _pose_item(parts, yaw - surf.yaw, [0, 0, 0])])[:, :2]
    lo, hi = -surf.half - V.min(0), surf.half - V.max(0)
    if np.any(lo > hi):
        return None
    c = _yaw(surf.yaw)[:2, :2] @ rng.uniform(lo, hi) + surf.center
    posed = _pose_item(parts, yaw, [c[0], c[1], surf.z])
    boxes = [_aabb(p) for p in posed]
    if surf.keepout is not None and any(
            np.all(b[3:5] > surf.keepout[:2]) and np.all(b[:2] < surf.keepout[2:]) for b in boxes):
        return None
    if any(occ.hits(b, GAP_MM) for b in boxes):
        return None
    for b in boxes:
        occ.add(b)
    return posed


def _item_yaw(rng: np.random.Generator, surf: _Surface, kind: str) -> float:
    """Yaw of a new item: books and half the rest square to the surface, the others at random.

    Example: ``_item_yaw(rng, surface, "books")``.
    """
    square = surf.yaw + np.pi / 2 * int(rng.integers(4))
    if kind == "books":
        return surf.yaw + np.pi * int(rng.integers(2))
    return square if rng.uniform() < 0.5 else float(rng.uniform(0, 2 * np.pi))


def _stack_surface(top: Prop, yaw: float, parent: _Surface) -> _Surface | None:
    """The flat top of a placed clutter box or upright cylinder as a new (small) surface, or None.

    Example: ``_stack_surface(posed[-1], yaw, surf)``.
    """
    upright = abs(np.asarray(top.R)[2, 2]) > 0.999
    if top.shape not in ("box", "cylinder") or not upright:
        return None
    z = float(_aabb(top)[5])
    half = np.asarray(top.scale[:2]) / 2 * (1.0 if top.shape == "box" else 0.7)
    room = parent.max_h - (z - parent.z)
    if half.min() < 45 or room < 50:
        return None
    return _Surface(center=np.asarray(top.t[:2], float), half=half, z=z, max_h=room, kind="stack",
                    weight=0.6 * float(4 * half.prod()) * 1e-6, yaw=yaw)


def _clutter(rng: np.random.Generator, surfaces: list, occ: _Occupancy, count: int) -> list:
    """Props of ``count`` clutter items on ``surfaces`` (and on each other), none overlapping.

    Example: ``_clutter(rng, surfaces, occ, 150)``.
    """
    props, placed = [], 0
    for _ in range(count * 40):
        if placed >= count:
            break
        w = np.array([s.weight for s in surfaces])
        surf = surfaces[int(rng.choice(len(surfaces), p=w / w.sum()))]
        parts, kind = _clutter_item(rng, surf)
        if not parts:
            continue
        yaw = _item_yaw(rng, surf, kind)
        posed = _try_place(rng, surf, parts, yaw, occ)
        if posed is None:
            continue
        props += posed
        placed += 1
        if kind in ("primitive", "stack", "jar") and (new := _stack_surface(posed[-1], yaw, surf)) is not None:
            surfaces.append(new)
    return props


def _floor_surfaces(W: float, D: float) -> list:
    """The floor as clutter surfaces: the whole room, plus 700 mm strips along the walls that weigh more.

    Example: ``_floor_surfaces(6000, 5000)``.
    """
    strip = 700.0
    rects = [(0, 0, W / 2, D / 2, 0.04), (0, D / 2 - strip / 2, W / 2, strip / 2, 0.25),
             (0, -D / 2 + strip / 2, W / 2, strip / 2, 0.25), (W / 2 - strip / 2, 0, strip / 2, D / 2, 0.25),
             (-W / 2 + strip / 2, 0, strip / 2, D / 2, 0.25)]
    return [_Surface(center=np.array([x, y]), half=np.array([hx, hy]), z=0.0, max_h=500.0, kind="floor",
                     weight=k * 4 * hx * hy * 1e-6) for x, y, hx, hy, k in rects]


def junkshop_layout(seed: int, room_size_mm=(6000.0, 5000.0, 3000.0), clutter: int = 150) -> SceneLayout:
    """A cluttered junk-shop interior, a deterministic function of ``seed`` (see the module docstring).

    ``room_size_mm`` is the interior (W along x, D along y, H), centred on x=y=0 with the floor at z=0;
    ``clutter`` is how many clutter items to place (a primitive, a bottle, a jar, a pile or a row of books;
    fewer only when the surfaces run out of room), so there are at least that many ``"clutter"`` props.

    Example: ``layout = junkshop_layout(0, clutter=100)``.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7919]))
    W, D, H = (float(v) for v in room_size_mm)
    occ = _Occupancy()
    shell = _room_shell(rng, W, D, H)
    wall_props, surfaces = _wall_furniture(rng, W, D, H, occ)
    table_props, table_surfaces = _tables(rng, W, D, occ)
    crate_props, crate_surfaces = _crates(rng, W, D, occ)
    lamp_props, lights = _lamps(rng, W, D, H)
    wall_props += _wall_frames(rng, W, D, occ, int(rng.integers(3, 9)))
    for p in lamp_props:
        occ.add(_aabb(p))
    surfaces += table_surfaces + crate_surfaces + _floor_surfaces(W, D)
    junk = _clutter(rng, surfaces, occ, int(clutter))
    inset = 50.0
    props = shell + wall_props + table_props + crate_props + lamp_props + junk
    for prop in props:  # patterns above are repeats across a prop's longest side; Prop wants repeats per metre
        prop.pattern_scale = float(prop.pattern_scale / (max(prop.scale) / 1000.0))
    return SceneLayout(props=props, lights=lights,
                       room_min=[-W / 2 + inset, -D / 2 + inset, inset],
                       room_max=[W / 2 - inset, D / 2 - inset, H - inset],
                       world_strength=float(rng.uniform(0.05, 0.15)))


# ---------------------------------------------------------------------------------------------------
# The scene kind


class Junkshop(SceneKind):
    """``scene.kind=junkshop``: ``scene.layouts`` procedural interiors, one per arrangement in turn."""

    name = "junkshop"
    planner = ProceduralInteriorPlanner
    builder = "layouts"
    replaced_by_blend_file = True

    def environment_key(self, cfg) -> tuple:
        """The interiors' seeds and the supports' flatness. Example: ``JUNKSHOP.environment_key(cfg)  # (0, 3, 0.95)``."""
        return cfg.scene.layout_seed, cfg.scene.layouts, cfg.scene.support_min_normal_z

    def environment(self, cfg, models_by_id: dict) -> list:
        """One planning environment per interior (seeds ``layout_seed``, ``layout_seed + 1``...).

        Example: ``[env.layout.world_strength for env in JUNKSHOP.environment(cfg, models_by_id)]``.
        """
        seeds = [cfg.scene.layout_seed + k for k in range(cfg.scene.layouts)]
        return [make_environment(junkshop_layout(seed), seed, cfg.scene.support_min_normal_z) for seed in seeds]


JUNKSHOP = Junkshop()
