"""The geometry nodes tree that draws every point of a splat mesh as a camera-facing splat.

Per point (as an instance, never realised) it does what a 3DGS rasterizer does:
project the 3D covariance through the Jacobian of the active camera's perspective
projection, add 0.3 px^2 of dilation, and place a flat octagon in the plane through
the Gaussian's mean parallel to the image plane. Offsets in that plane map linearly
to pixel offsets, so an octagon around the disc of radius E sigma (E = Extent, or
less where the splat fades below 1/255 sooner), stretched by a square root (Cholesky
factor) of the 2D covariance, covers the ellipse the rasterizer draws. The material
turns the octagon's `splat_uv` into alpha = min(0.99, o * exp(-r^2 / 2)).

Inputs of the modifier:
- Preview Density: fraction of splats shown in the viewport (a stable random subset).
- Preview In Render: apply the density in renders too (quick draft renders).
- Resolution X / Y: the render size in pixels (driven from the scene), for the
  dilation, which is defined in pixels.
- Face Camera: on (default), splats are exact from the scene's active camera; off, or
  when the scene has no camera, each Gaussian is drawn as a flat ellipse across its two
  largest axes (view-independent, a rough look for orbiting around in the viewport).
- Dilation (px^2), Extent (sigma), Seed, Near Clip.
- SH Degree: how many SH bands the colour uses (set from the data; 0 = base colour).
  The colour is evaluated per splat towards the active camera in object space, so the
  SH turn with the object.

The work is split into small nested groups (camera quad, oriented quad, one per SH
band): Blender re-checks a whole node tree after every node or link added from
Python, so the cost of adding a node grows with the tree: several small trees build
much faster than one big one.
"""

from __future__ import annotations

import math

import bpy

from yonosplat.errors import InputError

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
    # sqrt(2 ln 255): where even an opaque splat fades below 1/255, so nothing visible is cut.
    ("Extent", "NodeSocketFloat", 3.33, 0.5, 10.0),
    ("Seed", "NodeSocketInt", 0, None, None),
    ("Near Clip", "NodeSocketFloat", 0.01, 0.0, 1e6),
    ("SH Degree", "NodeSocketInt", 0, 0, 3),
)


def get_or_build_node_group(material: bpy.types.Material) -> bpy.types.NodeTree:
    """Reuse the file's splat node group if it is current, else build it (and its parts).

    Node and socket names move between Blender releases; a build that meets one this
    code does not know fails with the release and the missing piece named (the caller's
    scene transaction removes what was half built).
    """
    try:
        return _build_node_group(material)
    except (KeyError, IndexError, AttributeError, TypeError, RuntimeError) as exc:
        raise InputError(f"Blender {bpy.app.version_string}: the geometry-nodes splat tree cannot be built here "
                         f"({exc}); use the splat style 'Native' where Blender has it (5.3+), or a tested release "
                         f"(README, 'Install in Blender')") from exc


def _build_node_group(material: bpy.types.Material) -> bpy.types.NodeTree:
    return _group(names.NODE_GROUP_NAME, [("Geometry", "NodeSocketGeometry")] + [i[:2] for i in INPUTS],
                  [("Geometry", "NodeSocketGeometry")], lambda g, param, out: _build_main(g, param, out, material),
                  defaults={name: (default, low, high) for name, _, default, low, high in INPUTS})


def _group(name: str, inputs, outputs, build, defaults=None) -> bpy.types.NodeTree:
    """A node group called ``name`` of the current shading version, built once per file."""
    existing = bpy.data.node_groups.get(name)
    if existing is not None and existing.get(names.VERSION_PROPERTY) == names.SHADING_VERSION:
        return existing
    tree = bpy.data.node_groups.new(name, "GeometryNodeTree")
    tree[names.VERSION_PROPERTY] = names.SHADING_VERSION
    for socket_name, socket_type in outputs:
        tree.interface.new_socket(socket_name, in_out="OUTPUT", socket_type=socket_type)
    for socket_name, socket_type in inputs:
        socket = tree.interface.new_socket(socket_name, in_out="INPUT", socket_type=socket_type)
        default, low, high = (defaults or {}).get(socket_name, (None, None, None))
        if default is not None:
            socket.default_value = default
        if low is not None:
            socket.min_value, socket.max_value = low, high
    g = NodeGraph(tree)
    build(g, g.node("NodeGroupInput").outputs, g.node("NodeGroupOutput").inputs)
    return tree


def _call(g: NodeGraph, group: bpy.types.NodeTree, inputs: dict) -> bpy.types.Node:
    return g.node("GeometryNodeGroup", inputs, node_tree=group)


def _build_main(g: NodeGraph, param, out, material) -> None:
    # Spaces. The mesh lives in object space; the projection needs the camera's frame
    # with unit axes (Blender ignores a camera object's scale when rendering).
    self_info = g.node("GeometryNodeObjectInfo", {"Object": g.node("GeometryNodeSelfObject").outputs[0]},
                       transform_space="ORIGINAL")
    object_to_world = self_info.outputs["Transform"]
    camera = g.node("GeometryNodeInputActiveCamera").outputs[0]
    camera_info = g.node("GeometryNodeObjectInfo", {"Object": camera}, transform_space="ORIGINAL")
    camera_parts = g.node("FunctionNodeSeparateTransform", {"Transform": camera_info.outputs["Transform"]})
    camera_to_world = g.node("FunctionNodeCombineTransform", {
        "Translation": camera_parts.outputs["Translation"], "Rotation": camera_parts.outputs["Rotation"],
        "Scale": (1.0, 1.0, 1.0)}).outputs[0]
    world_to_object = g.node("FunctionNodeInvertMatrix", {"Matrix": object_to_world}).outputs["Matrix"]

    # Focal lengths in pixels from the camera's own projection matrix, which already
    # accounts for sensor fit and aspect: P[0][0] = 2 fx / W, P[1][1] = 2 fy / H.
    lens = g.node("GeometryNodeCameraInfo", {"Camera": camera})
    projection = g.node("FunctionNodeSeparateMatrix", {"Matrix": lens.outputs["Projection Matrix"]}).outputs
    fx = g.mul(projection[0], g.mul(param["Resolution X"], 0.5))
    fy = g.mul(projection[5], g.mul(param["Resolution Y"], 0.5))
    # With no active camera Blender reports a focal length of 0.
    has_camera = g.node("FunctionNodeCompare", {"A": lens.outputs["Focal Length"], "B": 0.0},
                        data_type="FLOAT", operation="GREATER_THAN").outputs["Result"]

    # How far (in sigma) a splat is visible: alpha = o exp(-r^2/2) falls below 1/255 at
    # r^2 = 2 ln(255 o). Trimming each quad there saves Cycles a transparent bounce for
    # every ray that would only have hit its invisible rim.
    opacity = _named_attribute(g, names.OPACITY, "FLOAT")
    visible_radius_sq = g.mul(g.math("LOGARITHM", g.math("MAXIMUM", g.mul(opacity, 255.0), 1e-6), 2.718281828459045),
                              2.0)
    extent = g.math("MINIMUM", param["Extent"], g.math("SQRT", g.math("MAXIMUM", visible_radius_sq, 0.0)))
    ever_visible = g.node("FunctionNodeCompare", {"A": visible_radius_sq, "B": 0.0},
                          data_type="FLOAT", operation="GREATER_THAN").outputs["Result"]

    camera_quad = _call(g, _camera_quad_group(), {
        "Object To World": object_to_world, "World To Object": world_to_object, "Camera To World": camera_to_world,
        "Focal X": fx, "Focal Y": fy, "Dilation": param["Dilation"], "Extent": extent})
    oriented = _call(g, _oriented_quad_group(), {"Extent": extent})
    facing = g.node("FunctionNodeBooleanMath", {0: param["Face Camera"], 1: has_camera}, operation="AND").outputs[0]
    quad_transform = g.node("GeometryNodeSwitch", {"Switch": facing, "False": oriented.outputs["Transform"],
                                                   "True": camera_quad.outputs["Transform"]},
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
                                                 "True": g.enabled_output(random_keep)}, input_type="BOOLEAN").outputs[0]
    in_front = g.node("FunctionNodeCompare", {"A": camera_quad.outputs["Depth"], "B": param["Near Clip"]},
                      data_type="FLOAT", operation="GREATER_THAN").outputs["Result"]
    not_facing = g.node("FunctionNodeBooleanMath", {0: facing}, operation="NOT").outputs[0]
    drawable = g.node("FunctionNodeBooleanMath", {0: in_front, 1: not_facing}, operation="OR").outputs[0]
    drawable = g.node("FunctionNodeBooleanMath", {0: drawable, 1: ever_visible}, operation="AND").outputs[0]
    selected = g.node("FunctionNodeBooleanMath", {0: density_keep, 1: drawable}, operation="AND").outputs[0]
    unselected = g.node("FunctionNodeBooleanMath", {0: selected}, operation="NOT").outputs[0]

    # The splat shape: an octagon around the unit disc (a square would waste a fifth of
    # its area, and every ray through it a transparent bounce). Its coordinates are in
    # units of the splat's extent; the material scales them to sigma.
    octagon = g.node("GeometryNodeMeshCircle", {"Vertices": 8, "Radius": 1.0 / math.cos(math.pi / 8)},
                     fill_type="NGON")
    quad = g.node("GeometryNodeStoreNamedAttribute", {"Geometry": octagon.outputs["Mesh"], "Name": names.SPLAT_UV,
                                                      "Value": g.node("GeometryNodeInputPosition").outputs[0]},
                  data_type="FLOAT_VECTOR", domain="POINT")
    quad = g.node("GeometryNodeSetMaterial", {"Geometry": quad.outputs[0], "Material": material})

    # Dropping the unselected points first means the colour is only evaluated for splats
    # drawn. It is stored on the points so that the instances inherit it; then the SH
    # bands go, so they are not copied onto a million instances.
    camera_in_object = g.node("FunctionNodeTransformPoint", {"Vector": camera_parts.outputs["Translation"],
                                                             "Transform": world_to_object}).outputs[0]
    position = g.node("GeometryNodeInputPosition").outputs[0]
    view_direction = g.vector_math("NORMALIZE", g.vector_math("SUBTRACT", position, camera_in_object))
    colour = _sh_colour(g, view_direction, param["SH Degree"], has_camera)
    kept = g.node("GeometryNodeDeleteGeometry", {"Geometry": param["Geometry"], "Selection": unselected},
                  domain="POINT", mode="ALL")
    coloured = g.node("GeometryNodeStoreNamedAttribute", {"Geometry": kept.outputs[0], "Name": names.SPLAT_COLOR,
                                                          "Value": colour}, data_type="FLOAT_VECTOR", domain="POINT")
    slim = g.node("GeometryNodeStoreNamedAttribute", {"Geometry": coloured.outputs[0], "Name": names.SPLAT_EXTENT,
                                                      "Value": extent}, data_type="FLOAT", domain="POINT")
    for pattern in (names.SH_REST_PREFIX + "*", names.SH_DC):
        slim = g.node("GeometryNodeRemoveAttribute", {"Geometry": slim.outputs[0], "Name": pattern})
        g.set_wildcard_pattern(slim)
    instances = g.node("GeometryNodeInstanceOnPoints", {"Points": slim.outputs[0], "Instance": quad.outputs[0]})
    placed = g.node("GeometryNodeSetInstanceTransform", {"Instances": instances.outputs[0],
                                                         "Transform": quad_transform})
    g.links.new(placed.outputs[0], out["Geometry"])


def _camera_quad_group() -> bpy.types.NodeTree:
    """Per Gaussian: the object-space transform of its camera-facing quad, and its depth."""
    matrix, value = "NodeSocketMatrix", "NodeSocketFloat"
    return _group("YoNoSplat Camera Quad",
                  [("Object To World", matrix), ("World To Object", matrix), ("Camera To World", matrix),
                   ("Focal X", value), ("Focal Y", value), ("Dilation", value), ("Extent", value)],
                  [("Transform", matrix), ("Depth", value)], _build_camera_quad)


def _build_camera_quad(g: NodeGraph, param, out) -> None:
    world_to_camera = g.node("FunctionNodeInvertMatrix", {"Matrix": param["Camera To World"]}).outputs["Matrix"]
    object_to_camera = _matrix_multiply_node(g, world_to_camera, param["Object To World"])
    fx, fy = param["Focal X"], param["Focal Y"]

    # The Gaussian's mean in the camera frame (Blender camera: x right, y up, looking down -z).
    position = g.node("GeometryNodeInputPosition").outputs[0]
    mean_camera = g.node("FunctionNodeTransformPoint", {"Vector": position, "Transform": object_to_camera}).outputs[0]
    x, y, z = g.separate_xyz(mean_camera)
    depth = g.mul(z, -1.0)

    # M = object_to_camera * R * S, so the camera-frame covariance is M M^T.
    gaussian_axes = g.node("FunctionNodeCombineTransform", {
        "Translation": (0.0, 0.0, 0.0), "Rotation": _named_attribute(g, names.ROTATION, "QUATERNION"),
        "Scale": _named_attribute(g, names.SCALE, "FLOAT_VECTOR")}).outputs[0]
    axes_transposed = g.node("FunctionNodeTransposeMatrix",
                             {"Matrix": _matrix_multiply_node(g, object_to_camera, gaussian_axes)}).outputs[0]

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

    # Quad frame in the camera: a pixel offset (dx, dy) at depth D is (dx D / fx, dy D / fy, 0);
    # the quad's unit coordinates stand for Extent sigma.
    metres_per_px_x = g.div(depth, fx)
    metres_per_px_y = g.div(depth, fy)
    l11, l21, l22 = (g.mul(entry, param["Extent"]) for entry in (l11, l21, l22))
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
    quad_in_world = _matrix_multiply_node(g, param["Camera To World"], quad_in_camera.outputs[0])
    g.links.new(_matrix_multiply_node(g, param["World To Object"], quad_in_world), out["Transform"])
    g.links.new(depth, out["Depth"])


def _oriented_quad_group() -> bpy.types.NodeTree:
    return _group("YoNoSplat Oriented Quad", [("Extent", "NodeSocketFloat")], [("Transform", "NodeSocketMatrix")],
                  _build_oriented_quad)


def _build_oriented_quad(g: NodeGraph, param, out) -> None:
    """Object-space quad transform spanning the Gaussian's two largest axes (Extent sigma)."""
    scale = g.vector_math("SCALE", _named_attribute(g, names.SCALE, "FLOAT_VECTOR"))
    g.feed(scale.node.inputs["Scale"], param["Extent"])
    gaussian_axes = g.node("FunctionNodeCombineTransform", {
        "Translation": (0.0, 0.0, 0.0), "Rotation": _named_attribute(g, names.ROTATION, "QUATERNION"),
        "Scale": scale}).outputs[0]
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
    position = g.node("GeometryNodeInputPosition").outputs[0]
    g.links.new(_matrix_from_columns(g, (first, second, normal, position)), out["Transform"])


def _sh_colour(g: NodeGraph, direction, degree, has_camera):
    """3DGS colour max(0, sum_k basis_k(direction) * sh_k + 0.5), bands up to ``degree``.

    Without a camera there is no view direction: the base colour only. A missing
    sh_rest attribute reads as zero, so a lower-degree object is still right.
    """
    total = g.vector_math("MULTIPLY_ADD", _named_attribute(g, names.SH_DC, "FLOAT_VECTOR"), (names.SH_C0,) * 3)
    g.feed(total.node.inputs[2], (0.5, 0.5, 0.5))
    by_degree = [total]
    for band in (1, 2, 3):
        by_degree.append(_call(g, _sh_band_group(band), {"Direction": direction, "Colour": by_degree[-1]}).outputs[0])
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


def _sh_band_group(band: int) -> bpy.types.NodeTree:
    """Colour + the terms of one SH band (1, 2 or 3) towards a unit direction."""
    vector = "NodeSocketVector"
    return _group(f"YoNoSplat SH Band {band}", [("Direction", vector), ("Colour", vector)], [("Colour", vector)],
                  lambda g, param, out: _build_sh_band(g, param, out, band))


def _build_sh_band(g: NodeGraph, param, out, band: int) -> None:
    x, y, z = g.separate_xyz(param["Direction"])
    xx, yy, zz = g.mul(x, x), g.mul(y, y), g.mul(z, z)
    c1, c2, c3 = names.SH_C1, names.SH_C2, names.SH_C3
    if band == 1:
        basis = [g.mul(y, -c1), g.mul(z, c1), g.mul(x, -c1)]
    elif band == 2:
        basis = [g.mul(g.mul(x, y), c2[0]), g.mul(g.mul(y, z), c2[1]),
                 g.mul(g.sub(g.sub(g.mul(zz, 2.0), xx), yy), c2[2]), g.mul(g.mul(x, z), c2[3]),
                 g.mul(g.sub(xx, yy), c2[4])]
    else:
        four_zz_minus = g.sub(g.sub(g.mul(zz, 4.0), xx), yy)
        basis = [g.mul(g.mul(y, g.sub(g.mul(xx, 3.0), yy)), c3[0]), g.mul(g.mul(g.mul(x, y), z), c3[1]),
                 g.mul(g.mul(y, four_zz_minus), c3[2]),
                 g.mul(g.mul(z, g.sub(g.sub(g.mul(zz, 2.0), g.mul(xx, 3.0)), g.mul(yy, 3.0))), c3[3]),
                 g.mul(g.mul(x, four_zz_minus), c3[4]), g.mul(g.mul(z, g.sub(xx, yy)), c3[5]),
                 g.mul(g.mul(x, g.sub(xx, g.mul(yy, 3.0))), c3[6])]
    first = band * band - 1  # index of the band's first coefficient among sh_rest_*
    total = param["Colour"]
    for offset, value in enumerate(basis):
        term = g.vector_math("SCALE", _named_attribute(g, names.sh_rest_name(first + offset), "FLOAT_VECTOR"))
        g.feed(term.node.inputs["Scale"], value)
        total = g.vector_math("ADD", total, term)
    g.links.new(total, out["Colour"])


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


def _matrix_multiply_node(g: NodeGraph, left, right):
    node = g.node("FunctionNodeMatrixMultiply")
    g.feed(node.inputs[0], left)
    g.feed(node.inputs[1], right)
    return node.outputs[0]


def _named_attribute(g: NodeGraph, name: str, data_type: str):
    node = g.node("GeometryNodeInputNamedAttribute", {"Name": name}, data_type=data_type)
    return node.outputs["Attribute"]
