"""Reading and setting the splat modifier's inputs on every supported Blender.

Up to 5.2 a geometry nodes modifier keeps its input values as ID properties keyed by
the socket identifier (``modifier["Socket_2"]``). From 5.3 they live in an RNA struct,
``modifier.properties.inputs.Socket_2.value``. Callers name inputs as the panel
shows them ("Preview Density") and never see either layout.
"""

from __future__ import annotations

import bpy


def input_identifier(node_group: bpy.types.NodeTree, name: str) -> str:
    """The socket identifier of the group input ``name``."""
    for item in node_group.interface.items_tree:
        if getattr(item, "in_out", None) == "INPUT" and item.name == name:
            return item.identifier
    raise KeyError(f"the node group {node_group.name!r} has no input named {name!r}")


def _uses_rna_inputs(modifier: bpy.types.NodesModifier) -> bool:
    return hasattr(modifier, "properties") and hasattr(modifier.properties, "inputs")


def get_input(modifier: bpy.types.NodesModifier, name: str):
    identifier = input_identifier(modifier.node_group, name)
    if _uses_rna_inputs(modifier):
        return getattr(modifier.properties.inputs, identifier).value
    return modifier[identifier]


def set_input(modifier: bpy.types.NodesModifier, name: str, value) -> None:
    identifier = input_identifier(modifier.node_group, name)
    if _uses_rna_inputs(modifier):
        getattr(modifier.properties.inputs, identifier).value = value
    else:
        modifier[identifier] = value


def input_data_path(modifier: bpy.types.NodesModifier, name: str) -> str:
    """The data path (from the object) of an input's value, for drivers and keyframes."""
    identifier = input_identifier(modifier.node_group, name)
    if _uses_rna_inputs(modifier):
        return f'modifiers["{modifier.name}"].properties.inputs.{identifier}.value'
    return f'modifiers["{modifier.name}"]["{identifier}"]'
