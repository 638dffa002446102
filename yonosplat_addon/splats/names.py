"""Names shared by the splat object's mesh, its geometry nodes and its material.

Kept in one place so that the builder, the node tree, the shader and the exporter
can never disagree about what an attribute is called.
"""

# Custom property on the object: marks a YoNoSplat Gaussian object (export checks it).
MARKER_PROPERTY = "yonosplat_splats"
SH_DEGREE_PROPERTY = "yonosplat_sh_degree"

# Per-point attributes of the mesh (POINT domain). Positions are the vertices.
SCALE = "scale"  # FLOAT_VECTOR, standard deviations along the Gaussian's own axes
ROTATION = "rotation"  # QUATERNION, wxyz, Gaussian axes -> object space
OPACITY = "opacity"  # FLOAT in [0, 1]
SH_DC = "f_dc"  # FLOAT_VECTOR, SH band 0 per RGB channel (colour = SH_C0 * f_dc + 0.5)
SH_REST_PREFIX = "sh_rest_"  # sh_rest_0 .. sh_rest_{K-2}: FLOAT_VECTOR, SH coefficient k+1 per channel

# Attribute of the instanced octagon: its position in units of the splat's extent.
SPLAT_UV = "splat_uv"
# Instance attribute written by the node tree: the 3DGS colour seen from the active camera.
SPLAT_COLOR = "splat_color"
# Instance attribute: how many sigma the splat's unit coordinates stand for.
SPLAT_EXTENT = "splat_extent"

MODIFIER_NAME = "YoNoSplat Splats"
NODE_GROUP_NAME = "YoNoSplat Splats"
MATERIAL_NAME = "YoNoSplat Splat"
# Bumped whenever the node tree or the material changes, so that an old one saved in a
# .blend file is rebuilt instead of silently reused.
SHADING_VERSION = 6
VERSION_PROPERTY = "yonosplat_shading_version"

# Real spherical harmonics constants (3DGS sign convention), defined once in the backend.
from yonosplat.core.sh import SH_C0, SH_C1, SH_C2, SH_C3  # noqa: E402, F401


def sh_rest_name(k: int) -> str:
    return f"{SH_REST_PREFIX}{k}"
