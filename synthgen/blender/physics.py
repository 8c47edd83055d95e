"""Rigid-body settling with Blender's Bullet world (bpy only).

A fresh rigid-body world is made for every frame and removed after, so one frame's simulation never
depends on the previous one (the result is a function of the frame's initial poses only).

Friction and damping are those of BlenderProc's BOP-challenge PBR scripts (friction 100, linear and angular
damping 0.99): bodies land and stop where they land instead of rolling on (with friction 0.8 and damping
0.2 / 0.3, a third of the targets of a table of cans roll off it: ``bench/bench_support.py --obj-id 4``).
"""

from __future__ import annotations

import bpy
import numpy as np

FRICTION = 100.0  # Bullet multiplies the two bodies' coefficients: contacts do not slide
LINEAR_DAMPING = 0.99  # fraction of the velocity lost per second
ANGULAR_DAMPING = 0.99


def settle(scene, active: list, passive: list, frames: int) -> list[np.ndarray]:
    """Drop ``active`` objects (convex-hull shapes) onto ``passive`` ones (mesh shapes) for ``frames`` steps.

    Returns the ``matrix_world`` of every active object at rest, as 4x4 numpy arrays (metres).

    Example: ``poses = settle(bpy.context.scene, [mug], [table], 90)``.
    """
    with bpy.context.temp_override(scene=scene):
        if scene.rigidbody_world is not None:
            bpy.ops.rigidbody.world_remove()
        bpy.ops.rigidbody.world_add()
    world = scene.rigidbody_world
    world.collection = bpy.data.collections.new("synthgen_rigid_bodies")
    world.substeps_per_frame = 10
    world.solver_iterations = 20
    world.point_cache.frame_start = 1
    world.point_cache.frame_end = frames + 1
    for obj in passive + active:
        world.collection.objects.link(obj)
    for obj in passive:
        obj.rigid_body.type = "PASSIVE"
        obj.rigid_body.collision_shape = "MESH"
        obj.rigid_body.friction = FRICTION
        # Blender's default margin is 4 cm: bodies would hover that high above every support.
        obj.rigid_body.use_margin = True
        obj.rigid_body.collision_margin = 0.0005
    for obj in active:
        rb = obj.rigid_body
        rb.type = "ACTIVE"
        rb.collision_shape = "CONVEX_HULL"
        rb.mass = 1.0
        rb.friction = FRICTION
        rb.restitution = 0.0
        rb.use_margin = True
        rb.collision_margin = 0.0005
        rb.linear_damping = LINEAR_DAMPING
        rb.angular_damping = ANGULAR_DAMPING
    for f in range(1, frames + 2):
        scene.frame_set(f)
    rest = [np.array(obj.matrix_world) for obj in active]
    collection = world.collection
    with bpy.context.temp_override(scene=scene):
        bpy.ops.rigidbody.world_remove()
    bpy.data.collections.remove(collection)
    scene.frame_set(1)
    return rest
