"""Scene kinds: where a recipe's targets live (``scene.kind``), one module each, registered here.

Every kind is a :class:`~synthgen.blender_scenes.kind.SceneKind` that owns what differs between kinds:
its recipe checks (``validate``), the planning environment built once per run in the parent
(``environment``), the planner of its frames (``planner``, a :class:`synthgen.generate.planning.ScenePlanner`
subclass) and the Blender builder that sets up the worker's scene (``builder``, a name that
``synthgen.blender.scene_builders`` resolves, fed with the planner's ``blender_setup()``). Everything here is
pure Python (no bpy); the rest of synthgen reaches kinds only through :func:`scene_kind`.

* ``none`` (``none.py``): one target floating over a 2D background; builder ``empty``;
* ``tabletop`` (``tabletop.py``): physics clutter on a table in a room; builder ``empty``;
* ``junkshop`` (``junkshop.py``): procedural shop interiors, planned by ``interior.py``; builder ``layouts``;
* ``blend`` (``blend.py``): the user's own .blend file, planned by ``interior.py``; builder ``blend_file``.

Adding a kind, e.g. a procedural kitchen, touches this folder only: write ``kitchen.py`` with a layout
function (a :class:`synthgen.generate.props.SceneLayout` of props) and the kind, and list it in :data:`SCENE_KINDS`::

    class Kitchen(SceneKind):
        name, planner, builder = "kitchen", ProceduralInteriorPlanner, "layouts"   # as the junk shop

        def environment(self, cfg, models_by_id):
            seed = cfg.scene.layout_seed
            return [make_environment(kitchen_layout(seed), seed, cfg.scene.support_min_normal_z)]

    KITCHEN = Kitchen()

``recipe=... scene.kind=kitchen`` then validates, plans and renders. Only a kind that needs Blender to do
something no builder does yet adds a builder to ``synthgen/blender/scene_builders.py``.
"""

from __future__ import annotations

from synthgen.generate.config import RecipeError
from synthgen.blender_scenes.blend import BLEND
from synthgen.blender_scenes.junkshop import JUNKSHOP
from synthgen.blender_scenes.kind import SceneKind
from synthgen.blender_scenes.none import FLOATING
from synthgen.blender_scenes.tabletop import TABLETOP

SCENE_KINDS: dict[str, SceneKind] = {kind.name: kind for kind in (FLOATING, TABLETOP, JUNKSHOP, BLEND)}


def scene_kind(name: str) -> SceneKind:
    """The registered kind called ``name``; :class:`synthgen.generate.config.RecipeError` for any other name.

    Example: ``scene_kind("junkshop").builder  # 'layouts'``.
    """
    if name not in SCENE_KINDS:
        raise RecipeError(f"bad value for 'scene.kind': '{name}' is not one of {', '.join(SCENE_KINDS)}")
    return SCENE_KINDS[name]


def implied_kind(scene) -> str:
    """``scene.kind`` once ``scene.blend=PATH`` is taken into account: the user's scene stands in for a kind
    it can replace (no scene, the procedural junk shop), so it becomes ``blend``.

    Example: ``implied_kind(OmegaConf.create({"kind": "none", "blend": "shop.blend"}))  # 'blend'``.
    """
    kind = SCENE_KINDS.get(scene.kind)
    return BLEND.name if scene.blend and kind is not None and kind.replaced_by_blend_file else scene.kind


def frame_planner(cfg, models: list, hulls: dict, environment=None):
    """The planner of every image of ``cfg``: its scene kind's planner in ``environment``
    (:meth:`SceneKind.environment`; None for kinds without a static scene).

    Example: ``frame_planner(cfg, models, {m.obj_id: hull_vertices(m.vertices) for m in models}).plan(7).objects``.
    """
    return scene_kind(cfg.scene.kind).planner(cfg, models, hulls, environment)
