"""Props in Blender: pooled primitives and model copies with one shared procedural material.

Per-frame props (distractors, occluders, dropped clutter) reuse pooled objects, so a long run creates
no new datablocks per frame (BlenderProc's memory growth comes from exactly that). Material values
live in object custom properties read by Attribute nodes, so one material serves every prop.
"""

from __future__ import annotations

import bpy
import numpy as np
from mathutils import Matrix

from ..color import srgb_to_linear
from ..props import PATTERNS, Prop, unit_mesh

MM = 0.001


def _attr(nodes, name: str):
    node = nodes.new("ShaderNodeAttribute")
    node.attribute_type = "OBJECT"
    node.attribute_name = name
    return node


def _compare(nodes, links, value_socket, k: int):
    node = nodes.new("ShaderNodeMath")
    node.operation = "COMPARE"
    links.new(value_socket, node.inputs[0])
    node.inputs[1].default_value = float(k)
    node.inputs[2].default_value = 0.5
    return node.outputs[0]


def _multiply(nodes, links, a, b):
    node = nodes.new("ShaderNodeMath")
    node.operation = "MULTIPLY"
    links.new(a, node.inputs[0])
    links.new(b, node.inputs[1])
    return node.outputs[0]


def _add(nodes, links, a, b):
    node = nodes.new("ShaderNodeMath")
    node.operation = "ADD"
    links.new(a, node.inputs[0])
    links.new(b, node.inputs[1])
    return node.outputs[0]


def prop_material():
    """The shared material: base colour mixed with a second colour by a checker, noise or stripe pattern
    (object custom properties ``sg_*`` pick colours, pattern, scale, roughness, metallic, emission).

    Example: ``mat = prop_material()``.
    """
    mat = bpy.data.materials.new("synthgen_prop")
    mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = nodes["Principled BSDF"]
    coords = nodes.new("ShaderNodeTexCoord")
    size = _attr(nodes, "sg_size_m")
    scaled = nodes.new("ShaderNodeVectorMath")
    scaled.operation = "MULTIPLY"
    links.new(coords.outputs["Object"], scaled.inputs[0])
    links.new(size.outputs["Vector"], scaled.inputs[1])
    freq = nodes.new("ShaderNodeVectorMath")
    freq.operation = "SCALE"
    links.new(scaled.outputs["Vector"], freq.inputs[0])
    links.new(_attr(nodes, "sg_pattern_scale").outputs["Fac"], freq.inputs["Scale"])
    checker = nodes.new("ShaderNodeTexChecker")
    checker.inputs["Scale"].default_value = 1.0
    noise = nodes.new("ShaderNodeTexNoise")
    noise.inputs["Scale"].default_value = 1.0
    wave = nodes.new("ShaderNodeTexWave")
    wave.inputs["Scale"].default_value = 1.0
    wave.inputs["Distortion"].default_value = 4.0
    for tex in (checker, noise, wave):
        links.new(freq.outputs["Vector"], tex.inputs["Vector"])
    pattern = _attr(nodes, "sg_pattern").outputs["Fac"]
    factor = None
    for k, tex in ((1, checker), (2, noise), (3, wave)):
        term = _multiply(nodes, links, _compare(nodes, links, pattern, k), tex.outputs["Fac"])
        factor = term if factor is None else _add(nodes, links, factor, term)
    mix = nodes.new("ShaderNodeMix")
    mix.data_type = "RGBA"
    links.new(factor, mix.inputs["Factor"])
    links.new(_attr(nodes, "sg_color").outputs["Color"], mix.inputs["A"])
    links.new(_attr(nodes, "sg_color2").outputs["Color"], mix.inputs["B"])
    links.new(mix.outputs["Result"], bsdf.inputs["Base Color"])
    links.new(_attr(nodes, "sg_roughness").outputs["Fac"], bsdf.inputs["Roughness"])
    links.new(_attr(nodes, "sg_metallic").outputs["Fac"], bsdf.inputs["Metallic"])
    links.new(mix.outputs["Result"], bsdf.inputs["Emission Color"])
    links.new(_attr(nodes, "sg_emission").outputs["Fac"], bsdf.inputs["Emission Strength"])
    return mat


def prop_matrix(prop: Prop) -> Matrix:
    """Object matrix (metres) of a prop: pose times per-axis scale (models are not scaled).

    Example: ``obj.matrix_basis = prop_matrix(prop)``.
    """
    M = np.eye(4)
    scale = np.ones(3) if prop.shape == "model" else np.asarray(prop.scale, float) * MM
    M[:3, :3] = np.asarray(prop.R, float).reshape(3, 3) * scale
    M[:3, 3] = np.asarray(prop.t, float) * MM
    return Matrix(M.tolist())


class PropBuilder:
    """Creates, pools and poses prop objects under ``root``. Example: ``PropBuilder(scene, root, models).place(props)``."""

    def __init__(self, scene, root, model_objects: dict):
        self.scene, self.root, self.model_objects = scene, root, model_objects
        self.material = None
        self.meshes = {}
        self.pool: dict[str, list] = {}
        self.static = []

    def _mesh(self, shape: str):
        if shape not in self.meshes:
            m = unit_mesh(shape)
            mesh = bpy.data.meshes.new(f"synthgen_unit_{shape}")
            mesh.from_pydata(np.asarray(m.vertices).tolist(), [], np.asarray(m.faces).tolist())
            mesh.update()
            if shape in ("sphere", "torus") and hasattr(mesh, "shade_smooth"):
                mesh.shade_smooth()
            if self.material is None:
                self.material = prop_material()
            mesh.materials.append(self.material)
            self.meshes[shape] = mesh
        return self.meshes[shape]

    def _new_object(self, prop: Prop, name: str):
        data = self.model_objects[prop.obj_id].data if prop.shape == "model" else self._mesh(prop.shape)
        obj = bpy.data.objects.new(name, data)
        self.scene.collection.objects.link(obj)
        obj.parent = self.root
        obj.matrix_parent_inverse = Matrix.Identity(4)
        obj.pass_index = 0
        return obj

    @staticmethod
    def _set(obj, prop: Prop) -> None:
        obj.matrix_basis = prop_matrix(prop)
        obj.hide_render = False
        obj.pass_index = 0
        if prop.shape == "model":
            return
        obj["sg_color"] = [*srgb_to_linear(np.asarray(prop.color, float)).tolist(), 1.0]
        obj["sg_color2"] = [*srgb_to_linear(np.asarray(prop.color2, float)).tolist(), 1.0]
        obj["sg_size_m"] = (np.asarray(prop.scale, float) * MM).tolist()
        obj["sg_pattern_scale"] = float(prop.pattern_scale)
        obj["sg_pattern"] = float(PATTERNS.index(prop.pattern))
        obj["sg_roughness"] = float(prop.roughness)
        obj["sg_metallic"] = float(prop.metallic)
        obj["sg_emission"] = float(prop.emission)

    def build_static(self, props: list) -> list:
        """Create objects for a static scene (built once). Example: ``builder.build_static(layout.props)``."""
        for i, prop in enumerate(props):
            obj = self._new_object(prop, f"synthgen_static_{i}")
            self._set(obj, prop)
            self.static.append(obj)
        return self.static

    def place(self, props: list) -> list:
        """Show exactly ``props`` this frame (pooled objects, grown on demand); returns their objects in order.

        Example: ``objs = builder.place([Prop("box", scale=[50, 50, 50])])``.
        """
        for objs in self.pool.values():
            for obj in objs:
                obj.hide_render = True
        used: dict[str, int] = {}
        out = []
        for prop in props:
            key = f"model_{prop.obj_id}" if prop.shape == "model" else prop.shape
            pool = self.pool.setdefault(key, [])
            k = used.get(key, 0)
            if k == len(pool):
                pool.append(self._new_object(prop, f"synthgen_prop_{key}_{k}"))
            used[key] = k + 1
            self._set(pool[k], prop)
            out.append(pool[k])
        return out
