"""Props in Blender: pooled primitives and model copies with one shared procedural material.

Per-frame props (distractors, occluders, dropped clutter) reuse pooled objects, so a long run creates
no new datablocks per frame (BlenderProc's memory growth comes from exactly that). Material values
live in object custom properties read by Attribute nodes, so one material serves every prop.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

from synthgen.generate.color import srgb_to_linear
from synthgen.generate.props import Prop, unit_mesh
from synthgen.blender.pbr import add_box_uvs, textured_material

MM = 0.001


def _attr(nodes, name: str):
    node = nodes.new("ShaderNodeAttribute")
    node.attribute_type = "OBJECT"
    node.attribute_name = name
    return node


def _pattern_factor(nodes, links, pattern: str):
    """Mix factor of ``pattern`` on the prop's own coordinates (repeats per metre), None for plain."""
    if pattern == "plain":
        return None
    coords = nodes.new("ShaderNodeTexCoord")
    scaled = nodes.new("ShaderNodeVectorMath")
    scaled.operation = "MULTIPLY"
    links.new(coords.outputs["Object"], scaled.inputs[0])
    links.new(_attr(nodes, "sg_size_m").outputs["Vector"], scaled.inputs[1])
    freq = nodes.new("ShaderNodeVectorMath")
    freq.operation = "SCALE"
    links.new(scaled.outputs["Vector"], freq.inputs[0])
    links.new(_attr(nodes, "sg_pattern_scale").outputs["Fac"], freq.inputs["Scale"])
    kind = {"checker": "ShaderNodeTexChecker", "noise": "ShaderNodeTexNoise", "stripes": "ShaderNodeTexWave"}[pattern]
    tex = nodes.new(kind)
    tex.inputs["Scale"].default_value = 1.0
    if pattern == "stripes":
        tex.inputs["Distortion"].default_value = 4.0
    links.new(freq.outputs["Vector"], tex.inputs["Vector"])
    return tex.outputs["Fac"]


def prop_material(pattern: str = "plain", emissive: bool = False):
    """A prop material: base colour mixed with a second colour by ``pattern`` (plain, checker, noise,
    stripes); object custom properties ``sg_*`` give colours, scale, roughness, metallic, emission.

    One material per pattern, so a shading point evaluates only its own texture (all three in one
    material cost every surface of a room the price of three procedural textures). Only ``emissive``
    materials link the emission strength: Cycles treats any surface with a linked emission as a possible
    light, and 50k such triangles made a shop frame 3x slower.

    Example: ``mat = prop_material("stripes")``.
    """
    mat = bpy.data.materials.new(f"synthgen_prop_{pattern}" + ("_emissive" if emissive else ""))
    mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = nodes["Principled BSDF"]
    color = _attr(nodes, "sg_color").outputs["Color"]
    factor = _pattern_factor(nodes, links, pattern)
    if factor is not None:
        mix = nodes.new("ShaderNodeMix")
        mix.data_type = "RGBA"
        links.new(factor, mix.inputs["Factor"])
        links.new(color, mix.inputs["A"])
        links.new(_attr(nodes, "sg_color2").outputs["Color"], mix.inputs["B"])
        color = mix.outputs["Result"]
    links.new(color, bsdf.inputs["Base Color"])
    links.new(_attr(nodes, "sg_roughness").outputs["Fac"], bsdf.inputs["Roughness"])
    links.new(_attr(nodes, "sg_metallic").outputs["Fac"], bsdf.inputs["Metallic"])
    if emissive:
        links.new(color, bsdf.inputs["Emission Color"])
        links.new(_attr(nodes, "sg_emission").outputs["Fac"], bsdf.inputs["Emission Strength"])
    return mat


def object_scale(prop: Prop) -> np.ndarray:
    """Per-axis scale of a prop's Blender object: its size in metres (unit meshes), 1 for models (metre meshes).

    Example: ``R = matrix_world[:3, :3] / object_scale(prop)``.
    """
    return np.ones(3) if prop.shape == "model" else np.asarray(prop.scale, float) * MM


def prop_matrix(prop: Prop) -> Matrix:
    """Object matrix (metres) of a prop: pose times per-axis scale (models are not scaled).

    Example: ``obj.matrix_basis = prop_matrix(prop)``.
    """
    M = np.eye(4)
    M[:3, :3] = np.asarray(prop.R, float).reshape(3, 3) * object_scale(prop)
    M[:3, 3] = np.asarray(prop.t, float) * MM
    return Matrix(M.tolist())


class PropBuilder:
    """Creates, pools and poses prop objects under ``root``. Example: ``PropBuilder(scene, root, models).place(props)``.

    ``textures``: the :class:`~synthgen.generate.textures.TextureSet` list of ``texture_root`` that props' ``texture``
    names refer to (one material per set, built on first use).
    """

    def __init__(self, scene, root, model_objects: dict, textures=(), texture_root: str = ""):
        self.scene, self.root, self.model_objects = scene, root, model_objects
        self.textures, self.texture_root = {t.name: t for t in textures}, Path(texture_root)
        self.materials = {}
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
            mesh.materials.append(self._material("plain", False))
            if self.textures:  # tangents for the texture sets' normal maps
                add_box_uvs(mesh)
            self.meshes[shape] = mesh
        return self.meshes[shape]

    def _material(self, pattern: str, emissive: bool, texture: str = ""):
        key = ("texture", texture) if texture else (pattern, emissive)
        if key not in self.materials:
            self.materials[key] = textured_material(self.textures[texture], self.texture_root) if texture \
                else prop_material(pattern, emissive)
        return self.materials[key]

    def _new_object(self, prop: Prop, name: str):
        data = self.model_objects[prop.obj_id].data if prop.shape == "model" else self._mesh(prop.shape)
        obj = bpy.data.objects.new(name, data)
        self.scene.collection.objects.link(obj)
        obj.parent = self.root
        obj.matrix_parent_inverse = Matrix.Identity(4)
        obj.pass_index = 0
        return obj

    def _set(self, obj, prop: Prop) -> None:
        obj.matrix_basis = prop_matrix(prop)
        obj.hide_render = False
        obj.pass_index = 0
        if prop.shape != "model":
            self._set_material(obj, prop)

    def _set_material(self, obj, prop: Prop) -> None:
        slot = obj.material_slots[0]
        slot.link = "OBJECT"
        material = self._material(prop.pattern, prop.emission > 0, prop.texture)
        if slot.material != material:
            slot.material = material
        obj["sg_color"] = [*srgb_to_linear(np.asarray(prop.color, float)).tolist(), 1.0]
        obj["sg_color2"] = [*srgb_to_linear(np.asarray(prop.color2, float)).tolist(), 1.0]
        obj["sg_size_m"] = (np.asarray(prop.scale, float) * MM).tolist()
        obj["sg_pattern_scale"] = float(prop.pattern_scale)
        obj["sg_roughness"] = float(prop.roughness)
        obj["sg_metallic"] = float(prop.metallic)
        obj["sg_emission"] = float(prop.emission)

    def build_static(self, props: list) -> list:
        """Create the objects of a static scene (built once) and return them.

        Example: ``room = builder.build_static(layout.props)``.
        """
        created = []
        for prop in props:
            obj = self._new_object(prop, f"synthgen_static_{len(self.static)}")
            self._set(obj, prop)
            self.static.append(obj)
            created.append(obj)
        return created

    def retexture(self, objects: list, props: list, textures: list) -> None:
        """Give the static ``objects`` of ``props`` this frame's texture sets (``textures``, "" procedural).

        Example: ``builder.retexture(room, layout.props, spec.layout_textures)``.
        """
        for obj, prop, texture in zip(objects, props, textures):
            if prop.shape != "model":
                self._set_material(obj, replace(prop, texture=texture))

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
