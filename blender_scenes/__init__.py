"""Scene builders for recipes: pure-Python layouts of :class:`synthgen.props.Prop` (no bpy).

A builder returns a :class:`synthgen.props.SceneLayout` (props, lamps, free room box); the Blender layer
(``synthgen.blender.props``) builds exactly those triangles and the planner ray casts and z-buffers the
same geometry. ``junkshop.junkshop_layout`` is the procedural shop interior of ``recipe=junkshop``; the
tabletop of ``recipe=clutter`` is small enough to live in ``synthgen.planning.tabletop_props``; a user's
``.blend`` (``scene.blend=PATH``) needs no builder.
"""
