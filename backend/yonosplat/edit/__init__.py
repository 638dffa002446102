"""Clean-up of Gaussian scenes: masks of the splats to keep, and the steps that apply them.

numpy only (no torch, no bpy), so the command line (`yonosplat filter`) and the Blender
add-on's Clean Up operators share one implementation:

- `filters.py`: NaN, value, box, sphere, size, SH degree and decimation;
- `voxels.py`: floaters and connected clusters, found on a sparse voxel grid;
- `steps.py`: a filter as a step with its parameters, run in order on a scene.

Moving a scene (Apply Transform) is `GaussianScene.transformed` in the core.
"""

from .filters import (COMPARATORS, decimate_mask, finite_mask, in_box_mask, in_sphere_mask, reduce_sh_degree,
                      size_mask, value_mask)
from .steps import Step, apply_steps, kept_or_fail
from .voxels import cluster_mask, floaters_mask

__all__ = ["COMPARATORS", "Step", "apply_steps", "cluster_mask", "decimate_mask", "finite_mask", "floaters_mask",
           "in_box_mask", "in_sphere_mask", "kept_or_fail", "reduce_sh_degree", "size_mask", "value_mask"]
