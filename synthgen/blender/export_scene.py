"""``python -m synthgen.blender.export_scene IN.blend OUT.npz``: a .blend's world-space triangles (mm).

Evaluates every visible mesh object (modifiers applied) and writes ``vertices`` (N,3), ``faces`` (M,3)
and the scene's bounding box, for planning support surfaces and lines of sight without Blender.
"""

from __future__ import annotations

import sys

import bpy
import numpy as np


def scene_triangles():
    """World-space vertices (mm) and triangle indices of all renderable mesh objects of the open file.

    Example: ``V, F = scene_triangles()``.
    """
    depsgraph = bpy.context.evaluated_depsgraph_get()
    Vs, Fs, offset = [], [], 0
    for obj in bpy.context.scene.objects:
        if obj.type not in ("MESH", "CURVE", "SURFACE", "META", "FONT") or obj.hide_render:
            continue
        ev = obj.evaluated_get(depsgraph)
        mesh = ev.to_mesh()
        mesh.calc_loop_triangles()
        n, m = len(mesh.vertices), len(mesh.loop_triangles)
        if n and m:
            co = np.empty(n * 3, np.float64)
            mesh.vertices.foreach_get("co", co)
            tri = np.empty(m * 3, np.int64)
            mesh.loop_triangles.foreach_get("vertices", tri)
            M = np.array(ev.matrix_world)
            V = co.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]
            Vs.append(V * 1000.0)
            Fs.append(tri.reshape(-1, 3) + offset)
            offset += n
        ev.to_mesh_clear()
    if not Vs:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    return np.concatenate(Vs), np.concatenate(Fs)


def main(argv) -> int:
    """Entry point. Example: ``python -m synthgen.blender.export_scene shop.blend shop.npz``."""
    src, dst = argv
    bpy.ops.wm.open_mainfile(filepath=src)
    V, F = scene_triangles()
    if len(F) == 0:
        print(f"scene.blend={src}: holds no renderable mesh", file=sys.stderr)
        return 2
    np.savez_compressed(dst, vertices=V, faces=F)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
