"""Depth-peel materials and the catcher sphere (docs/design.md, "Depth peeling in Cycles").

Every material of the mesh is swapped for a copy whose surface lets the camera ray
through and writes shader AOVs: NOCS from the object coordinates, depth (View Z Depth),
the albedo chain of the original material, and a constant 1 that sums to the hit count.
Layer k's AOVs are gated on Light Path "Transparent Depth" == k.

Two ways to find the last hit along a pixel's ray:

- ``build_portal_material`` + ``make_catcher`` (``peel_mode: "portal"``, the default):
  one render per view. A large sphere around the object, the camera inside it, sends
  every camera ray that reaches it back along itself (a Ray Portal BSDF whose new
  direction is the ray's incoming vector). Travelling back, the first mesh surface the
  ray meets is the last hit of the forward ray; there the mesh's material is a holdout,
  which ends the path, and writes the ``*_last`` AOVs. Light Path "Portal Depth" tells
  the way back (1) from the way out (0); "Transparent Depth" counts the surfaces met.
- ``build_peel_material`` (``peel_mode: "two_pass"`` and the per-layer baseline): the
  hit count of a first render is read back through an image texture in Window
  coordinates and the ``*_last`` AOVs gate on Transparent Depth == count - 1.

``build_shaded_material`` (``peel_colour: "shaded"``): after the peel, the original material
where a shading point lies at or behind the pixel's last hit, transparent where it lies in
front of it (its camera depth below a per-pixel threshold read back through an image texture
in Window coordinates): the shaded render of the last-hit surface alone.

Nothing here changes between the views of a job (only the camera moves), so Cycles
keeps its BVH from the first peel render to the last.
"""

from __future__ import annotations

import bmesh
import bpy

from shapenetcoco.pipeline.job import PASS_ALBEDO_LAST, PASS_DEPTH_LAST, PASS_HITS, PASS_NOCS_LAST, layer_pass

CATCHER_NAME = "__peel_catcher"


def albedo_socket_source(material):
    """The node output feeding the Principled BSDF's Base Color, or a constant colour."""
    if material is None or not material.use_nodes or material.node_tree is None:
        colour = tuple(material.diffuse_color) if material is not None else (0.7, 0.7, 0.7, 1.0)
        return None, colour
    for node in material.node_tree.nodes:
        if node.type == "BSDF_PRINCIPLED":
            socket = node.inputs["Base Color"]
            if socket.is_linked:
                return socket.links[0].from_socket, None
            return None, tuple(socket.default_value)
    return None, (0.7, 0.7, 0.7, 1.0)


class Graph:
    """Small helpers to add shader nodes to one node tree."""

    def __init__(self, tree):
        self.nodes, self.links = tree.nodes, tree.links

    def new(self, kind: str, **props):
        node = self.nodes.new(kind)
        for key, value in props.items():
            setattr(node, key, value)
        return node

    def math(self, op, a, b=None, vector=False):
        node = self.new("ShaderNodeVectorMath" if vector else "ShaderNodeMath", operation=op)
        for i, value in enumerate((a, b)):
            if value is None:
                continue
            if hasattr(value, "is_linked") or hasattr(value, "links"):
                self.links.new(value, node.inputs[i])
            else:
                node.inputs[i].default_value = value
        return node.outputs["Value"] if op == "DOT_PRODUCT" else node.outputs[0]

    def equals(self, a, b):
        """1 where a == b (integers held as floats), else 0."""
        out = self.math("COMPARE", a, b)
        out.node.inputs[2].default_value = 0.5
        return out

    def aov(self, name, socket, kind):
        node = self.new("ShaderNodeOutputAOV", aov_name=name)
        self.links.new(socket, node.inputs["Color" if kind == "COLOR" else "Value"])

    def gated(self, gate, vec_socket=None, value_socket=None):
        if vec_socket is not None:
            node = self.new("ShaderNodeVectorMath", operation="SCALE")
            self.links.new(vec_socket, node.inputs[0])
            self.links.new(gate, node.inputs["Scale"])
            return node.outputs[0]
        return self.math("MULTIPLY", value_socket, gate)

    def mix(self, factor, first, second):
        """Closure ``first`` where factor is 0, ``second`` where it is 1."""
        node = self.new("ShaderNodeMixShader")
        self.links.new(factor, node.inputs[0])
        self.links.new(first, node.inputs[1])
        self.links.new(second, node.inputs[2])
        return node.outputs[0]

    def light_path(self):
        """(sent back, transparent depth): 1 once the ray has passed the catcher's portal
        (Light Path "Portal Depth" >= 1), 0 on its way out; the surfaces met so far."""
        path = self.new("ShaderNodeLightPath")
        return self.math("GREATER_THAN", path.outputs["Portal Depth"], 0.5), path.outputs["Transparent Depth"]


def _peel_copy(material):
    """A copy of ``material`` whose surface output is unlinked; its albedo chain is kept."""
    peel = material.copy() if material is not None else bpy.data.materials.new("peel")
    peel.name = f"__peel_{material.name if material else 'none'}"
    peel.use_nodes = True
    tree = peel.node_tree
    albedo_socket, albedo_const = albedo_socket_source(peel)
    output = next((n for n in tree.nodes if n.type == "OUTPUT_MATERIAL" and n.is_active_output), None)
    if output is None:
        output = tree.nodes.new("ShaderNodeOutputMaterial")
    for link in list(output.inputs["Surface"].links) + list(output.inputs["Displacement"].links):
        tree.links.remove(link)
    g = Graph(tree)
    if albedo_socket is None:
        rgb = g.new("ShaderNodeRGB")
        rgb.outputs[0].default_value = albedo_const
        albedo_socket = rgb.outputs[0]
    return peel, g, output, albedo_socket


def _nocs(g: Graph, nocs: dict):
    texcoord = g.new("ShaderNodeTexCoord")
    shifted = g.math("SUBTRACT", texcoord.outputs["Object"], tuple(nocs["centre"]), vector=True)
    scaled = g.math("SCALE", shifted, None, vector=True)
    scaled.node.inputs["Scale"].default_value = 1.0 / float(nocs["diagonal"])
    return g.math("ADD", scaled, (0.5, 0.5, 0.5), vector=True), texcoord


def _transparent(g: Graph):
    node = g.new("ShaderNodeBsdfTransparent")
    node.inputs["Color"].default_value = (1, 1, 1, 1)
    return node.outputs["BSDF"]


def build_peel_material(material, nocs: dict, layers: int, count_image):
    """Two-render peel: fully transparent, the last-hit AOVs gated on the hit count read
    from ``count_image`` (Window coordinates, Closest)."""
    peel, g, output, albedo = _peel_copy(material)
    g.links.new(_transparent(g), output.inputs["Surface"])
    nocs_vec, texcoord = _nocs(g, nocs)
    depth_in_layer = g.new("ShaderNodeLightPath").outputs["Transparent Depth"]
    view_z = g.new("ShaderNodeCameraData").outputs["View Z Depth"]
    one = g.new("ShaderNodeValue")
    one.outputs[0].default_value = 1.0
    g.aov(PASS_HITS, one.outputs[0], "VALUE")
    for k in range(layers):
        gate = g.equals(depth_in_layer, float(k))
        g.aov(layer_pass("nocs", k), g.gated(gate, vec_socket=nocs_vec), "COLOR")
        g.aov(layer_pass("depth", k), g.gated(gate, value_socket=view_z), "VALUE")
    count_tex = g.new("ShaderNodeTexImage", image=count_image, interpolation="Closest", extension="EXTEND")
    g.links.new(texcoord.outputs["Window"], count_tex.inputs["Vector"])
    gate_last = g.equals(depth_in_layer, g.math("SUBTRACT", count_tex.outputs["Color"], 1.0))
    g.aov(PASS_NOCS_LAST, g.gated(gate_last, vec_socket=nocs_vec), "COLOR")
    g.aov(PASS_DEPTH_LAST, g.gated(gate_last, value_socket=view_z), "VALUE")
    g.aov(PASS_ALBEDO_LAST, g.gated(gate_last, vec_socket=albedo), "COLOR")
    return peel


def build_portal_material(material, nocs: dict, layers: int):
    """One-render peel: transparent on the way out (hit count, first ``layers`` layers),
    a holdout that ends the path on the way back (the last hit), with the catcher sphere."""
    peel, g, output, albedo = _peel_copy(material)
    back, depth_in_layer = g.light_path()
    out = g.math("SUBTRACT", 1.0, back)
    g.links.new(g.mix(back, _transparent(g), g.new("ShaderNodeHoldout").outputs[0]), output.inputs["Surface"])
    nocs_vec, _ = _nocs(g, nocs)
    view_z = g.new("ShaderNodeCameraData").outputs["View Z Depth"]
    g.aov(PASS_HITS, out, "VALUE")
    for k in range(layers):
        gate = g.math("MULTIPLY", g.equals(depth_in_layer, float(k)), out)
        g.aov(layer_pass("nocs", k), g.gated(gate, vec_socket=nocs_vec), "COLOR")
        g.aov(layer_pass("depth", k), g.gated(gate, value_socket=view_z), "VALUE")
        g.aov(layer_pass("albedo", k), g.gated(gate, vec_socket=albedo), "COLOR")  # for rays that find no way back
    g.aov(PASS_NOCS_LAST, g.gated(back, vec_socket=nocs_vec), "COLOR")
    g.aov(PASS_DEPTH_LAST, g.gated(back, value_socket=view_z), "VALUE")
    g.aov(PASS_ALBEDO_LAST, g.gated(back, vec_socket=albedo), "COLOR")
    return peel


def catcher_material():
    """Ray Portal back along the ray where a ray on its way out reaches the sphere after
    meeting the mesh; transparent everywhere else (rays that met nothing, the way back)."""
    mat = bpy.data.materials.new("__peel_catcher")
    mat.use_nodes = True
    tree = mat.node_tree
    for node in list(tree.nodes):
        if node.type != "OUTPUT_MATERIAL":
            tree.nodes.remove(node)
    output = next(n for n in tree.nodes if n.type == "OUTPUT_MATERIAL")
    g = Graph(tree)
    back, met = g.light_path()
    # rays that met no surface on the way out (Transparent Depth 0) have nothing to fetch
    send_back = g.math("MULTIPLY", g.math("SUBTRACT", 1.0, back), g.math("GREATER_THAN", met, 0.5))
    geometry = g.new("ShaderNodeNewGeometry")
    portal = g.new("ShaderNodeBsdfRayPortal")
    g.links.new(geometry.outputs["Position"], portal.inputs["Position"])
    g.links.new(geometry.outputs["Incoming"], portal.inputs["Direction"])
    g.links.new(g.mix(send_back, _transparent(g), portal.outputs[0]), output.inputs["Surface"])
    return mat


def make_catcher(scene, centre, radius: float):
    """The catcher: a UV sphere of ``radius`` around ``centre`` (every camera inside it, every
    surface of the mesh nearer to each camera than the sphere along any ray)."""
    mesh = bpy.data.meshes.new(CATCHER_NAME)
    bm = bmesh.new()
    bmesh.ops.create_uvsphere(bm, u_segments=24, v_segments=12, radius=radius)
    bm.to_mesh(mesh)
    bm.free()
    mesh.materials.append(catcher_material())
    obj = bpy.data.objects.new(CATCHER_NAME, mesh)
    obj.location = tuple(float(c) for c in centre)
    scene.collection.objects.link(obj)
    return obj


def build_shaded_material(material, front_image):
    """``material`` as it shades, made transparent (to camera, shadow and bounce rays alike)
    wherever the shading point's camera depth (View Z Depth) lies below the threshold that
    ``front_image`` holds (R channel, Closest, at any resolution; 0 outside the image and off the
    mask, so there nothing is removed), looked up at ``(Window - offset) * scale``: the surfaces
    in front of the last hit. Returns (material, offset socket, scale socket): the caller sets
    them per view to the box the map covers."""
    shaded = material.copy() if material is not None else bpy.data.materials.new("shaded")
    shaded.name = f"__shaded_{material.name if material else 'none'}"
    shaded.use_nodes = True
    tree = shaded.node_tree
    output = next((n for n in tree.nodes if n.type == "OUTPUT_MATERIAL" and n.is_active_output), None)
    if output is None:
        output = tree.nodes.new("ShaderNodeOutputMaterial")
    g = Graph(tree)
    links = output.inputs["Surface"].links
    if links:
        surface = links[0].from_socket
    else:  # a material without a surface: the grey of a material-less mesh
        bsdf = g.new("ShaderNodeBsdfPrincipled")
        bsdf.inputs["Base Color"].default_value = (0.7, 0.7, 0.7, 1.0)
        surface = bsdf.outputs[0]
    texcoord = g.new("ShaderNodeTexCoord")
    # the map covers a box of the frame: (window - offset) * scale, set per view
    shifted = g.math("SUBTRACT", texcoord.outputs["Window"], (0.0, 0.0, 0.0), vector=True)
    boxed = g.math("MULTIPLY", shifted, (1.0, 1.0, 1.0), vector=True)
    front = g.new("ShaderNodeTexImage", image=front_image, interpolation="Closest", extension="CLIP")
    g.links.new(boxed, front.inputs["Vector"])
    channels = g.new("ShaderNodeSeparateColor")
    g.links.new(front.outputs["Color"], channels.inputs["Color"])
    view_z = g.new("ShaderNodeCameraData").outputs["View Z Depth"]
    in_front = g.math("MULTIPLY", g.math("LESS_THAN", view_z, channels.outputs["Red"]),
                      g.math("GREATER_THAN", view_z, 0.0))
    g.links.new(g.mix(in_front, surface, _transparent(g)), output.inputs["Surface"])
    return shaded, shifted.node.inputs[1], boxed.node.inputs[1]
