"""PBR texture-set materials and the HDRI world light in Blender (sets and maps found by :mod:`synthgen.generate.textures`).

Our unit primitives have no UVs, so the image maps are box-projected on the object's own coordinates
scaled by its size in metres (``sg_size_m``), ``TILES_PER_M`` repeats per metre whatever the prop's size.
The tangent-space normal map needs tangents: :func:`add_box_uvs` gives the unit meshes a UV map that
follows the same per-face projection axes. Every image is loaded once per worker (``check_existing``).
"""

from __future__ import annotations

import math
from pathlib import Path

import bpy
import numpy as np

from synthgen.generate.sampling import WorldLight
from synthgen.generate.textures import TextureSet

TILES_PER_M = 1.0  # texture repeats per metre: scanned PBR sets cover about 1-2 m
BOX_BLEND = 0.2  # blend between the sides of the box projection
BUMP_STRENGTH = 0.3
BUMP_DISTANCE_M = 0.005


def load_image(path: Path, colorspace: str = ""):
    """Load an image once per process; ``colorspace`` "Non-Color" for data maps (roughness, normal, height),
    "" keeps Blender's choice (sRGB for 8-bit files, linear for HDRIs).

    Example: ``img = load_image(Path("Wood_1K_Roughness.jpg"), "Non-Color")``.
    """
    image = bpy.data.images.load(str(path), check_existing=True)
    if colorspace and image.colorspace_settings.name != colorspace:
        image.colorspace_settings.name = colorspace
    return image


def add_box_uvs(mesh) -> None:
    """UV map ``UVMap`` of a mesh: each face projected on the two object axes other than its normal's largest.

    Example: ``add_box_uvs(bpy.data.meshes["synthgen_unit_box"])``.
    """
    n = len(mesh.polygons)
    normals, totals = np.empty(3 * n), np.empty(n, np.int32)
    mesh.polygons.foreach_get("normal", normals)
    mesh.polygons.foreach_get("loop_total", totals)
    co = np.empty(3 * len(mesh.vertices))
    mesh.vertices.foreach_get("co", co)
    loop_vertex = np.empty(len(mesh.loops), np.int32)
    mesh.loops.foreach_get("vertex_index", loop_vertex)
    axis = np.repeat(np.abs(normals.reshape(n, 3)).argmax(axis=1), totals)  # polygons' loops are consecutive
    pairs = np.array([[1, 2], [0, 2], [0, 1]])[axis]
    uv = np.take_along_axis(co.reshape(-1, 3)[loop_vertex], pairs, axis=1) + 0.5
    mesh.uv_layers.new(name="UVMap").data.foreach_set("uv", uv.astype(np.float32).ravel())


def _object_attr(nodes, name: str):
    node = nodes.new("ShaderNodeAttribute")
    node.attribute_type = "OBJECT"
    node.attribute_name = name
    return node


def textured_material(texture: TextureSet, root: Path):
    """A material of one PBR set: Color to Base Color, Roughness, the normal map (DirectX green flipped) and the
    displacement map as bump (no true displacement).

    Example: ``mat = textured_material(find_texture_sets(d)[0], Path(d))``.
    """
    mat = bpy.data.materials.new(f"synthgen_texture_{texture.name}")
    mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = nodes["Principled BSDF"]
    metres = nodes.new("ShaderNodeVectorMath")
    metres.operation = "MULTIPLY"
    links.new(nodes.new("ShaderNodeTexCoord").outputs["Object"], metres.inputs[0])
    links.new(_object_attr(nodes, "sg_size_m").outputs["Vector"], metres.inputs[1])
    tiles = nodes.new("ShaderNodeVectorMath")
    tiles.operation = "SCALE"
    tiles.inputs["Scale"].default_value = TILES_PER_M
    links.new(metres.outputs["Vector"], tiles.inputs[0])

    def image(rel: str, data: bool):
        node = nodes.new("ShaderNodeTexImage")
        node.image = load_image(root / rel, "Non-Color" if data else "sRGB")
        node.projection = "BOX"
        node.projection_blend = BOX_BLEND
        links.new(tiles.outputs["Vector"], node.inputs["Vector"])
        return node.outputs["Color"]

    links.new(image(texture.color, False), bsdf.inputs["Base Color"])
    if texture.roughness:
        links.new(image(texture.roughness, True), bsdf.inputs["Roughness"])
    normal = None
    if texture.normal:
        color = image(texture.normal, True)
        if texture.normal_directx:  # DirectX maps store green down: flip it to OpenGL's (Blender's) convention
            split, join, flip = nodes.new("ShaderNodeSeparateColor"), nodes.new("ShaderNodeCombineColor"), \
                nodes.new("ShaderNodeMath")
            flip.operation = "SUBTRACT"
            flip.inputs[0].default_value = 1.0
            links.new(color, split.inputs["Color"])
            links.new(split.outputs["Green"], flip.inputs[1])
            for channel, out in (("Red", split.outputs["Red"]), ("Green", flip.outputs["Value"]),
                                 ("Blue", split.outputs["Blue"])):
                links.new(out, join.inputs[channel])
            color = join.outputs["Color"]
        node = nodes.new("ShaderNodeNormalMap")
        node.space = "TANGENT"
        node.uv_map = "UVMap"
        links.new(color, node.inputs["Color"])
        normal = node.outputs["Normal"]
    if texture.displacement:
        bump = nodes.new("ShaderNodeBump")
        bump.inputs["Strength"].default_value = BUMP_STRENGTH
        bump.inputs["Distance"].default_value = BUMP_DISTANCE_M
        links.new(image(texture.displacement, True), bump.inputs["Height"])
        if normal is not None:
            links.new(normal, bump.inputs["Normal"])
        normal = bump.outputs["Normal"]
    if normal is not None:
        links.new(normal, bsdf.inputs["Normal"])
    return mat


class HdriWorld:
    """An Environment Texture (equirectangular HDRI, rotated about z) feeding the world's Background node.

    Example: ``hdri = HdriWorld(world, background, Path(d)); hdri.apply(WorldLight("sky.hdr", 90.0, 1.0))``.
    """

    def __init__(self, world, background, root: Path):
        nodes, self.links = world.node_tree.nodes, world.node_tree.links
        self.background, self.root = background, Path(root)
        self.env = nodes.new("ShaderNodeTexEnvironment")
        self.mapping = nodes.new("ShaderNodeMapping")
        self.links.new(nodes.new("ShaderNodeTexCoord").outputs["Generated"], self.mapping.inputs["Vector"])
        self.links.new(self.mapping.outputs["Vector"], self.env.inputs["Vector"])

    def apply(self, world: WorldLight | None) -> None:
        """Light the world with ``world`` (``hdri`` relative to the folder, ``rotation_deg``); None unlinks the map.

        Example: ``hdri.apply(spec.world)``.
        """
        color = self.background.inputs["Color"]
        for link in list(color.links):
            self.links.remove(link)
        if world is None:
            return
        self.env.image = load_image(self.root / world.hdri)
        self.mapping.inputs["Rotation"].default_value = (0.0, 0.0, math.radians(world.rotation_deg))
        self.links.new(self.env.outputs["Color"], color)
