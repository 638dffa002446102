"""The geometry nodes tree that draws every point of a splat mesh as a camera-facing splat.

Per point (as an instance, never realised) it does what a 3DGS rasterizer does:
project the 3D covariance through the Jacobian of the active camera's perspective
projection, add 0.3 px^2 of dilation, and place a quad in the plane through the
Gaussian's mean parallel to the image plane. Offsets in that plane map linearly to
pixel offsets, so a quad whose local corners are (+-E, +-E) in units of sigma,
stretched by a square root (Cholesky factor) of the 2D covariance, shows the same
ellipse the rasterizer draws. The material turns the quad's `splat_uv` into
alpha = min(0.99, o * exp(-r^2 / 2)).

Inputs of the modifier:
- Preview Density: fraction of splats shown in the viewport (a stable random subset).
- Preview In Render: apply the density in renders too (draft renders, and tests,
  since background Blender never counts as a viewport).
- Resolution X / Y: the render size in pixels (driven from the scene), for the
  dilation, which is defined in pixels.
- Face Camera: on (default), splats are exact from the scene's active camera; off, or
  when the scene has no camera, each Gaussian is drawn as a flat ellipse across its two
  largest axes (view-independent, a rough look for orbiting around in the viewport).
- Dilation (px^2), Extent (sigma), Seed, Near Clip.
- SH Degree: how many SH bands the colour uses (set from the data; 0 = base colour).
  The colour is evaluated per splat towards the active camera in object space, so the
  SH turn with the object.
"""

from __future__ import annotations

import bpy

from . import names
from .graph import NodeGraph

# (name, socket type, default, min, max) of the modifier's inputs, in panel order.
INPUTS = (
    ("Preview Density", "NodeSocketFloat", 0.2, 0.0, 1.0),
    ("Preview In Render", "NodeSocketBool", False, None, None),
    ("Face Camera", "NodeSocketBool", True, None, None),
    ("Resolution X", "NodeSocketInt", 1920, 1, 65536),
    ("Resolution Y", "NodeSocketInt", 1080, 1, 65536),
    ("Dilation", "NodeSocketFloat", 0.3, 0.0, 100.0),
    ("Extent", "NodeSocketFloat", 3.0, 0.5, 10.0),
    ("Seed", "NodeSocketInt", 0, None, None),
    ("Near Clip", "NodeSocketFloat", 0.01, 0.0, 1e6),
    ("SH Degree", "NodeSocketInt", 0, 0, 3),
)


def input_identifier(node_group: bpy.types.NodeTree, name: str) -> str:
    """The key under which a modifier stores the value of the group input ``name``."""
    for item in node_group.interface.items_tree:
        if getattr(item, "in_out", None) == "INPUT" and item.name == name:
            return item.identifier
    raise KeyError(f"the splat node group has no input named {name!r}")


def get_or_build_node_group(material: bpy.types.Material) -> bpy.types.NodeTree:
    """Reuse the file's splat node group if it is current, else build it."""
    existing = bpy.data.node_groups.get(names.NODE_GROUP_NAME)
    if existing is not None and existing.get(names.VERSION_PROPERTY) == names.SHADING_VERSION:
        return existing
    tree = bpy.data.node_groups.new(names.NODE_GROUP_NAME, "GeometryNodeTree")
    tree[names.VERSION_PROPERTY] = names.SHADING_VERSION
    _build(tree, material)
    return tree


def _declare_interface(tree: bpy.types.NodeTree) -> None:
    tree.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    for name, socket_type, default, low, high in INPUTS:
        socket = tree.interface.new_socket(name, in_out="INPUT", socket_type=socket_type)
        socket.default_value = default
        if low is not None:
            socket.min_value = low
            socket.max_value = high


def _build(tree: bpy.types.NodeTree, material: bpy.types.Material) -> None:
    _declare_interface(tree)
    g = NodeGraph(tree)
    group_in = g.node("NodeGroupInput")
    group_out = g.node("NodeGroupOutput")
    param = group_in.outputs

    # Spaces. The mesh lives in object space; the projection needs the camera's frame
    # with unit axes (Blender ignores a camera object's scale when rendering).
    self_info = g.node("GeometryNodeObjectInfo", {"Object": g.node("GeometryNodeSelfObject").outputs[0]},
                       transform_space="ORIGINAL")
    object_to_world = self_info.outputs["Transform"]
    camera = g.node("GeometryNodeInputActiveCamera").outputs[0]
    camera_info = g.node("GeometryNodeObjectInfo", {"Object": camera}, transform_space="ORIGINAL")
    camera_parts = g.node("FunctionNodeSeparateTransform", {"Transform": camera_info.outputs["Transform"]})
    camera_to_world = g.node("FunctionNodeCombineTransform", {
        "Translation": camera_parts.outputs["Translation"],
        "Rotation": camera_parts.outputs["Rotation"],
        "Scale": (1.0, 1.0, 1.0)}).outputs[0]
    world_to_camera = g.node("FunctionNodeInvertMatrix", {"Matrix": camera_to_world}).outputs["Matrix"]
    object_to_camera = _matmul(g, world_to_camera, object_to_world)
    world_to_object = g.node("FunctionNodeInvertMatrix", {"Matrix": object_to_world}).outputs["Matrix"]

    # Focal lengths in pixels from the camera's own projection matrix, which already
    # accounts for sensor fit and aspect: P[0][0] = 2 fx / W, P[1][1] = 2 fy / H.
    projection = g.node("GeometryNodeCameraInfo", {"Camera": camera}).outputs["Projection Matrix"]
    projection_parts = g.node("FunctionNodeSeparateMatrix", {"Matrix": projection}).outputs
    fx = g.mul(projection_parts[0], g.mul(param["Resolution X"], 0.5))
    fy = g.mul(projection_parts[5], g.mul(param["Resolution Y"], 0.5))
    # With no active camera Blender reports a focal length of 0.
    has_camera = g.node("FunctionNodeCompare", {"A": g.node("GeometryNodeCameraInfo", {"Camera": camera}).outputs[
        "Focal Length"], "B": 0.0}, data_type="FLOAT", operation="GREATER_THAN").outputs["Result"]

    # The Gaussian's mean in the camera frame (Blender camera: x right, y up, looking down -z).
    position = g.node("GeometryNodeInputPosition").outputs[0]
    mean_camera = g.node("FunctionNodeTransformPoint", {"Vector": position, "Transform": object_to_camera}).outputs[0]
    x, y, z = g.separate_xyz(mean_camera)
    depth = g.mul(z, -1.0)

    # M = object_to_camera * R * S, so the camera-frame covariance is M M^T.
    scale = _named_attribute(g, names.SCALE, "FLOAT_VECTOR")
    rotation = _named_attribute(g, names.ROTATION, "QUATERNION")
    gaussian_axes = g.node("FunctionNodeCombineTransform", {
        "Translation": (0.0, 0.0, 0.0), "Rotation": rotation, "Scale": scale}).outputs[0]
    axes_in_camera = _matmul(g, object_to_camera, gaussian_axes)
    axes_transposed = g.node("FunctionNodeTransposeMatrix", {"Matrix": axes_in_camera}).outputs[0]

    # Rows of the projection Jacobian J (pixels per unit): the image x = fx X / D, y = fy Y / D.
    inv_depth = g.div(1.0, depth)
    inv_depth_sq = g.mul(inv_depth, inv_depth)
    jacobian_row_x = g.combine_xyz(g.mul(fx, inv_depth), 0.0, g.mul(g.mul(fx, x), inv_depth_sq))
    jacobian_row_y = g.combine_xyz(0.0, g.mul(fy, inv_depth), g.mul(g.mul(fy, y), inv_depth_sq))
    # T = J M (2x3); each row is M^T applied to a row of J.
    t_row_x = g.node("FunctionNodeTransformDirection", {"Direction": jacobian_row_x,
                                                        "Transform": axes_transposed}).outputs[0]
    t_row_y = g.node("FunctionNodeTransformDirection", {"Direction": jacobian_row_y,
                                                        "Transform": axes_transposed}).outputs[0]

    # 2D covariance [[a, b], [b, c]] = T T^T + dilation * I, and its Cholesky factor L.
    cov_a = g.add(g.dot(t_row_x, t_row_x), param["Dilation"])
    cov_b = g.dot(t_row_x, t_row_y)
    cov_c = g.add(g.dot(t_row_y, t_row_y), param["Dilation"])
    l11 = g.math("SQRT", cov_a)
    l21 = g.div(cov_b, l11)
    l22 = g.math("SQRT", g.math("MAXIMUM", g.sub(cov_c, g.mul(l21, l21)), 1e-12))

    # Quad frame in the camera: a pixel offset (dx, dy) at depth D is (dx D / fx, dy D / fy, 0).
    metres_per_px_x = g.div(depth, fx)
    metres_per_px_y = g.div(depth, fy)
    quad_in_camera = g.node("FunctionNodeCombineMatrix")
    columns = (
        (g.mul(l11, metres_per_px_x), g.mul(l21, metres_per_px_y), 0.0, 0.0),
        (0.0, g.mul(l22, metres_per_px_y), 0.0, 0.0),
        (0.0, 0.0, metres_per_px_x, 0.0),  # any non-zero normal keeps the matrix invertible
        (x, y, z, 1.0),
    )
    for column, values in enumerate(columns):
        for row, value in enumerate(values):
            g.feed(quad_in_camera.inputs[column * 4 + row], value)
    quad_in_object = _matmul(g, world_to_object, _matmul(g, camera_to_world, quad_in_camera.outputs[0]))

    oriented = _oriented_quad(g, gaussian_axes, scale, position)
    facing = g.node("FunctionNodeBooleanMath", {0: param["Face Camera"], 1: has_camera}, operation="AND").outputs[0]
    quad_transform = g.node("GeometryNodeSwitch", {"Switch": facing, "False": oriented, "True": quad_in_object},
                            input_type="MATRIX").outputs[0]

    # Which points become splats: in front of the camera (when facing it), and in the
    # viewport (or when asked) a stable random subset of Preview Density.
    random_keep = g.node("FunctionNodeRandomValue", data_type="BOOLEAN")
    g.feed(random_keep.inputs["Probability"], param["Preview Density"])
    g.feed(random_keep.inputs["ID"], g.node("GeometryNodeInputIndex").outputs[0])
    g.feed(random_keep.inputs["Seed"], param["Seed"])
    previewing = g.node("FunctionNodeBooleanMath", {0: g.node("GeometryNodeIsViewport").outputs[0],
                                                    1: param["Preview In Render"]}, operation="OR").outputs[0]
    density_keep = g.node("GeometryNodeSwitch", {"Switch": previewing, "False": True,
                                                 "True": random_keep.outputs[3]}, input_type="BOOLEAN").outputs[0]
    in_front = g.node("FunctionNodeCompare", {"A": depth, "B": param["Near Clip"]},
                      data_type="FLOAT", operation="GREATER_THAN").outputs["Result"]
    not_facing = g.node("FunctionNodeBooleanMath", {0: facing}, operation="NOT").outputs[0]
    drawable = g.node("FunctionNodeBooleanMath", {0: in_front, 1: not_facing}, operation="OR").outputs[0]
    selected = g.node("FunctionNodeBooleanMath", {0: density_keep, 1: drawable}, operation="AND").outputs[0]

    # The quad: corners at (+-Extent, +-Extent), which are also its sigma coordinates.
    extent_twice = g.mul(param["Extent"], 2.0)
    grid = g.node("GeometryNodeMeshGrid", {"Size X": extent_twice, "Size Y": extent_twice,
                                           "Vertices X": 2, "Vertices Y": 2})
    quad = g.node("GeometryNodeStoreNamedAttribute", {"Geometry": grid.outputs["Mesh"], "Name": names.SPLAT_UV,
                                                      "Value": g.node("GeometryNodeInputPosition").outputs[0]},
                  data_type="FLOAT_VECTOR", domain="POINT")
    quad = g.node("GeometryNodeSetMaterial", {"Geometry": quad.outputs[0], "Material": material})

    # The colour seen from the camera, stored on the points so that the instances inherit
    # it; then the SH bands go, so they are not copied onto a million instances.
    camera_in_object = g.node("FunctionNodeTransformPoint", {"Vector": camera_parts.outputs["Translation"],
                                                             "Transform": world_to_object}).outputs[0]
    view_direction = g.vector_math("NORMALIZE", g.vector_math("SUBTRACT", position, camera_in_object))
    colour = _sh_colour(g, view_direction, param["SH Degree"], has_camera)
    # Dropping the unselected points first means the colour is only evaluated for splats drawn.
    unselected = g.node("FunctionNodeBooleanMath", {0: selected}, operation="NOT").outputs[0]
    kept = g.node("GeometryNodeDeleteGeometry", {"Geometry": param["Geometry"], "Selection": unselected},
                  domain="POINT", mode="ALL")
    coloured = g.node("GeometryNodeStoreNamedAttribute", {"Geometry": kept.outputs[0], "Name": names.SPLAT_COLOR,
                                                          "Value": colour}, data_type="FLOAT_VECTOR", domain="POINT")
    slim = coloured
    for pattern in (names.SH_REST_PREFIX + "*", names.SH_DC):
        slim = g.node("GeometryNodeRemoveAttribute", {"Geometry": slim.outputs[0], "Name": pattern})
        slim.inputs["Pattern Mode"].default_value = "Wildcard"
    instances = g.node("GeometryNodeInstanceOnPoints", {"Points": slim.outputs[0], "Instance": quad.outputs[0]})
    placed = g.node("GeometryNodeSetInstanceTransform", {"Instances": instances.outputs[0],
                                                         "Transform": quad_transform})
    g.links.new(placed.outputs[0], group_out.inputs[0])


def _sh_colour(g: NodeGraph, direction, degree, has_camera):
    """3DGS colour max(0, sum_k basis_k(direction) * sh_k + 0.5), bands up to ``degree``.

    Without a camera there is no view direction: the base colour only. A missing
    sh_rest attribute reads as zero, so a lower-degree object is still right.
    """
    x, y, z = g.separate_xyz(direction)
    xx, yy, zz = g.mul(x, x), g.mul(y, y), g.mul(z, z)
    c2, c3 = names.SH_C2, names.SH_C3
    bands = [
        [g.mul(y, -names.SH_C1), g.mul(z, names.SH_C1), g.mul(x, -names.SH_C1)],
        [g.mul(g.mul(x, y), c2[0]), g.mul(g.mul(y, z), c2[1]),
         g.mul(g.sub(g.sub(g.mul(zz, 2.0), xx), yy), c2[2]), g.mul(g.mul(x, z), c2[3]), g.mul(g.sub(xx, yy), c2[4])],
        [g.mul(g.mul(y, g.sub(g.mul(xx, 3.0), yy)), c3[0]), g.mul(g.mul(g.mul(x, y), z), c3[1]),
         g.mul(g.mul(y, g.sub(g.sub(g.mul(zz, 4.0), xx), yy)), c3[2]),
         g.mul(g.mul(z, g.sub(g.sub(g.mul(zz, 2.0), g.mul(xx, 3.0)), g.mul(yy, 3.0))), c3[3]),
         g.mul(g.mul(x, g.sub(g.sub(g.mul(zz, 4.0), xx), yy)), c3[4]), g.mul(g.mul(z, g.sub(xx, yy)), c3[5]),
         g.mul(g.mul(x, g.sub(xx, g.mul(yy, 3.0))), c3[6])],
    ]
    total = g.vector_math("MULTIPLY_ADD", _named_attribute(g, names.SH_DC, "FLOAT_VECTOR"), (names.SH_C0,) * 3)
    g.feed(total.node.inputs[2], (0.5, 0.5, 0.5))
    by_degree = [total]
    coefficient = 0
    for band in bands:
        for basis in band:
            term = _named_attribute(g, names.sh_rest_name(coefficient), "FLOAT_VECTOR")
            total = g.vector_math("MULTIPLY_ADD", term, g.combine_xyz(basis, basis, basis))
            g.feed(total.node.inputs[2], by_degree[-1] if coefficient == 0 else previous)
            previous = total
            coefficient += 1
        by_degree.append(total)
    # Only the chosen degree's field is evaluated: the switch index is a single value.
    chosen = g.node("GeometryNodeIndexSwitch", data_type="VECTOR")
    while len(chosen.index_switch_items) < 4:
        chosen.index_switch_items.new()
    g.feed(chosen.inputs["Index"], degree)
    for item, field in enumerate(by_degree):
        g.feed(chosen.inputs[f"Item_{item}"], field)
    view_dependent = g.node("GeometryNodeSwitch", {"Switch": has_camera, "False": by_degree[0],
                                                   "True": chosen.outputs[0]}, input_type="VECTOR").outputs[0]
    return g.vector_math("MAXIMUM", view_dependent, (0.0, 0.0, 0.0))


def _oriented_quad(g: NodeGraph, gaussian_axes, scale, position):
    """Object-space quad transform spanning the Gaussian's two largest axes (in sigma units)."""
    sx, sy, sz = g.separate_xyz(scale)
    x_smallest = g.mul(g.math("LESS_THAN", sx, g.add(sy, 1e-12)), g.math("LESS_THAN", sx, g.add(sz, 1e-12)))
    y_over_z = g.math("GREATER_THAN", sy, sz)
    smallest = g.mul(g.sub(1.0, x_smallest), g.add(1.0, y_over_z))  # 0 (x), 1 (y) or 2 (z)
    axes = [g.node("FunctionNodeTransformDirection", {"Direction": direction, "Transform": gaussian_axes}).outputs[0]
            for direction in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))]
    first = _pick(g, smallest, (axes[1], axes[0], axes[0]))
    second = _pick(g, smallest, (axes[2], axes[2], axes[1]))
    # A thin but non-zero normal keeps the transform invertible even for flat Gaussians.
    normal = g.vector_math("SCALE", g.vector_math("NORMALIZE", g.vector_math("CROSS_PRODUCT", first, second)))
    g.feed(normal.node.inputs["Scale"], g.mul(g.vector_math("LENGTH", first), 0.01))
    return _matrix_from_columns(g, (first, second, normal, position))


def _pick(g: NodeGraph, index, vectors):
    switch = g.node("GeometryNodeIndexSwitch", data_type="VECTOR")
    while len(switch.index_switch_items) < len(vectors):
        switch.index_switch_items.new()
    g.feed(switch.inputs["Index"], g.node("FunctionNodeFloatToInt", {0: index}, rounding_mode="ROUND").outputs[0])
    for item, vector in enumerate(vectors):
        g.feed(switch.inputs[f"Item_{item}"], vector)
    return switch.outputs[0]


def _matrix_from_columns(g: NodeGraph, columns):
    """A 4x4 affine matrix whose first three columns are axes and whose last is a point."""
    matrix = g.node("FunctionNodeCombineMatrix")
    for column, vector in enumerate(columns):
        for row, component in enumerate(g.separate_xyz(vector)):
            g.feed(matrix.inputs[column * 4 + row], component)
    return matrix.outputs[0]


def _matmul(g: NodeGraph, left, right):
    node = g.node("FunctionNodeMatrixMultiply")
    g.feed(node.inputs[0], left)
    g.feed(node.inputs[1], right)
    return node.outputs[0]


def _named_attribute(g: NodeGraph, name: str, data_type: str):
    node = g.node("GeometryNodeInputNamedAttribute", {"Name": name}, data_type=data_type)
    return node.outputs["Attribute"]
