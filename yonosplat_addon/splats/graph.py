"""A thin helper for building node trees from Python without a page of link calls.

Every helper takes either a socket (which gets linked) or a plain value (which
becomes the input's default), and returns the output socket, so node math reads
almost like ordinary arithmetic.
"""

from __future__ import annotations

from typing import Any

import bpy


class NodeGraph:
    def __init__(self, tree: bpy.types.NodeTree):
        self.tree = tree
        self.nodes = tree.nodes
        self.links = tree.links

    def node(self, bl_idname: str, inputs: dict | None = None, **properties: Any) -> bpy.types.Node:
        """Add a node, set its properties first (they can change its sockets), then its inputs."""
        new = self.nodes.new(bl_idname)
        for key, value in properties.items():
            setattr(new, key, value)
        for key, value in (inputs or {}).items():
            self.feed(new.inputs[key], value)
        return new

    def feed(self, socket: bpy.types.NodeSocket, value: Any) -> None:
        if isinstance(value, bpy.types.NodeSocket):
            self.links.new(value, socket)
        else:
            socket.default_value = value

    # Sockets and options that moved between Blender releases ----------------------
    @staticmethod
    def enabled_output(node: bpy.types.Node) -> bpy.types.NodeSocket:
        """The one output a typed node shows for its data type.

        Up to 5.1 nodes such as Random Value keep one hidden output per data type;
        from 5.2 they have a single output that changes type.
        """
        shown = [socket for socket in node.outputs if socket.enabled]
        if len(shown) != 1:
            raise RuntimeError(f"Blender {bpy.app.version_string}: node {node.bl_idname} shows {len(shown)} "
                               f"outputs where one was expected")
        return shown[0]

    @staticmethod
    def set_wildcard_pattern(node: bpy.types.Node) -> None:
        """Remove Named Attribute matches names with * (a node property up to 4.5, an input from 5.0)."""
        if "Pattern Mode" in node.inputs:
            node.inputs["Pattern Mode"].default_value = "Wildcard"
        else:
            node.pattern_mode = "WILDCARD"

    # Scalar and vector arithmetic -------------------------------------------------
    def math(self, operation: str, a: Any, b: Any = 0.0, c: Any = 0.0) -> bpy.types.NodeSocket:
        node = self.node("ShaderNodeMath", operation=operation)
        self.feed(node.inputs[0], a)
        self.feed(node.inputs[1], b)
        self.feed(node.inputs[2], c)
        return node.outputs[0]

    def add(self, a, b):
        return self.math("ADD", a, b)

    def sub(self, a, b):
        return self.math("SUBTRACT", a, b)

    def mul(self, a, b):
        return self.math("MULTIPLY", a, b)

    def div(self, a, b):
        return self.math("DIVIDE", a, b)

    def vector_math(self, operation: str, a: Any, b: Any = (0.0, 0.0, 0.0)) -> bpy.types.NodeSocket:
        node = self.node("ShaderNodeVectorMath", operation=operation)
        self.feed(node.inputs[0], a)
        self.feed(node.inputs[1], b)
        return node.outputs["Value"] if operation in {"DOT_PRODUCT", "LENGTH", "DISTANCE"} else node.outputs["Vector"]

    def dot(self, a, b):
        return self.vector_math("DOT_PRODUCT", a, b)

    def combine_xyz(self, x: Any, y: Any, z: Any) -> bpy.types.NodeSocket:
        return self.node("ShaderNodeCombineXYZ", {"X": x, "Y": y, "Z": z}).outputs[0]

    def separate_xyz(self, vector: bpy.types.NodeSocket) -> tuple:
        node = self.node("ShaderNodeSeparateXYZ", {"Vector": vector})
        return node.outputs["X"], node.outputs["Y"], node.outputs["Z"]
