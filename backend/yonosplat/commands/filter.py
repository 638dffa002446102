"""`yonosplat filter IN OUT --filter-...`: clean up a Gaussian splat file, filters in the order given.

The options are named as PlayCanvas splat-transform names its filters, and the NaN,
value, box and sphere filters keep what it keeps (yonosplat.edit.filters says how).
"""

from __future__ import annotations

import argparse
import re
import time
from pathlib import Path


class _AddStep(argparse.Action):
    """Appends (option, text) to args.steps, so that filters run in the order given."""

    def __call__(self, parser, namespace, values, option_string=None):
        steps = list(getattr(namespace, "steps", None) or [])
        steps.append((option_string, values))
        namespace.steps = steps


# option -> (metavar or None for a flag, help)
OPTIONS = {
    "--filter-nan": (None, "remove splats with a NaN or infinite value, or a zero rotation"),
    "--filter-value": ("NAME,CMP,VALUE", "keep splats where NAME CMP VALUE; CMP is lt, lte, gt, gte, eq or neq; "
                       "NAME as in a 3DGS PLY (x, opacity, scale_0, f_dc_0, f_rest_3, rot_0, ...); opacity, scale_i "
                       "and f_dc_i in the units a viewer shows (add _raw for the stored logit, log or SH value)"),
    "--filter-box": ("x,y,z,X,Y,Z", "keep splats whose centre lies in the box from (x, y, z) to (X, Y, Z)"),
    "--filter-sphere": ("x,y,z,RADIUS", "keep splats whose centre lies inside the sphere"),
    "--filter-size": ("SIZE|N%", "remove splats whose largest standard deviation exceeds SIZE, or the N%% largest"),
    "--filter-floaters": ("[SIZE,OPACITY,MIN]", "remove splats that add to no solid voxel (voxel SIZE, a voxel is "
                          "solid from OPACITY, a splat counts from MIN); default 0.05,0.1,0.004"),
    "--filter-cluster": ("[SIZE,OPACITY,MIN]", "keep the connected cluster of solid voxels at --seed-pos, or the "
                         "one holding most splats; default 1.0,0.999,0.1"),
    "--filter-harmonics": ("N", "drop the SH bands above degree N (0 to the file's degree)"),
    "--decimate": ("COUNT|N%", "keep the COUNT (or N%%) most important splats (opacity times their largest "
                   "cross-section); the others are dropped, not merged"),
}


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "filter", help="clean up a Gaussian splat file: floaters, crops, sizes, SH bands, decimation",
        description="Apply clean-up filters to a Gaussian splat file, in the order given, and write the result. "
                    "Reads and writes every format of 'yonosplat convert' (each file's extension picks it).")
    p.add_argument("input", type=Path, help="the splat file to read")
    p.add_argument("output", type=Path, help="the file to write (its extension picks the format)")
    for option, (metavar, text) in OPTIONS.items():
        if metavar is None:
            p.add_argument(option, nargs=0, action=_AddStep, help=text)
        elif metavar.startswith("["):
            p.add_argument(option, nargs="?", const="", metavar=metavar.strip("[]"), action=_AddStep, help=text)
        else:
            p.add_argument(option, metavar=metavar, action=_AddStep, help=text)
    p.add_argument("--seed-pos", metavar="x,y,z", help="the point whose cluster --filter-cluster keeps")
    p.set_defaults(func=run, steps=[])
    # Lists that start with a minus sign ("--filter-box -1,-1,-1,1,1,1") are values, not options.
    p._negative_number_matcher = re.compile(r"^-[\d.]+(e[-+]?\d+)?(,[-+]?[\d.]*(e[-+]?\d+)?)*$")


def run(args: argparse.Namespace) -> int:
    from ..edit import apply_steps
    from ..errors import InputError
    from ..io.formats import check_conversion, format_of, read_splats, write_splats

    steps = [parse_step(option, text, args.seed_pos) for option, text in args.steps]
    if not steps:
        raise InputError(f"no filter given; add one or more of {', '.join(OPTIONS)} (yonosplat filter --help)")
    check_conversion(args.input, args.output)
    start = time.perf_counter()
    rows = None
    if format_of(args.input).key == "ply":
        from ..io.ply import ROW_KEY, read_ply_rows, write_ply_rows

        # The bands no step needs are not read at all; a plain PLY's kept rows are written as they are.
        scene, rows = read_ply_rows(args.input, max_sh_degree=_sh_degree_needed(steps))
        if format_of(args.output).key != "ply":
            rows, scene = None, _without_row_numbers(scene)
    else:
        scene = read_splats(args.input)
    before = scene.num_gaussians
    scene, done = apply_steps(scene, steps)
    if rows is not None:
        kept = scene.extra[ROW_KEY]
        write_ply_rows(args.output, rows, None if len(kept) == before else kept, scene.sh_degree)
        report = {"quantised": None}
    else:
        report = write_splats(args.output, scene)
    seconds = time.perf_counter() - start
    for step, removed in done:
        detail = f"SH degree {scene.sh_degree}" if step.kind == "harmonics" else f"removed {removed:,}"
        print(f"{step.label}: {detail}")
    print(f"{before:,} -> {scene.num_gaussians:,} Gaussians (SH degree {scene.sh_degree}) -> {args.output} "
          f"({args.output.stat().st_size / 2**20:.2f} MiB, {seconds:.2f} s)")
    if report["quantised"]:
        print(f"note: {report['quantised']}")
    return 0


def _without_row_numbers(scene):
    from ..io.ply import ROW_KEY

    scene.extra.pop(ROW_KEY, None)
    return scene


def _sh_degree_needed(steps) -> int | None:
    """The highest SH degree any step can see: the lowest --filter-harmonics degree when no
    value filter reads an f_rest coefficient; None when every band may be needed."""
    if any(step.kind == "value" and str(step.params.get("name", "")).startswith("f_rest") for step in steps):
        return None
    degrees = [step.params.get("degree") for step in steps if step.kind == "harmonics"]
    degrees = [degree for degree in degrees if isinstance(degree, int) and degree >= 0]
    return min(degrees) if degrees else None


def parse_step(option: str, text, seed_text: str | None = None):
    """The `Step` of one command-line option and its text."""
    from ..edit import Step
    from ..errors import InputError

    if option == "--filter-nan":
        return Step("nan")
    if option == "--filter-value":
        parts = [part.strip() for part in str(text).split(",")]
        try:
            if len(parts) != 3:
                raise ValueError
            return Step("value", {"name": parts[0], "comparator": parts[1], "value": float(parts[2])})
        except ValueError:
            raise InputError(f"{option} {text}: expected NAME,CMP,VALUE such as opacity,gt,0.1") from None
    if option == "--filter-box":
        values = _numbers(option, text, (6,), "six numbers: the minimum corner x,y,z then the maximum X,Y,Z")
        return Step("box", {"low": values[:3], "high": values[3:]})
    if option == "--filter-sphere":
        values = _numbers(option, text, (4,), "four numbers: the centre x,y,z and the radius")
        return Step("sphere", {"centre": values[:3], "radius": values[3]})
    if option == "--filter-size":
        size = _amount(option, text, "size")
        return Step("size", {"largest_percent": size["percent"]} if "percent" in size else size)
    if option in ("--filter-floaters", "--filter-cluster"):
        names = ("voxel_size", "opacity_cutoff", "min_contribution")
        given = _numbers(option, text, (1, 2, 3), "up to three numbers: voxel size, opacity, contribution") \
            if str(text).strip() else []
        params = dict(zip(names, given))
        if option == "--filter-floaters":
            return Step("floaters", params)
        if seed_text is not None:
            params["seed"] = _numbers("--seed-pos", seed_text, (3,), "three numbers x,y,z")
        return Step("cluster", params)
    if option == "--filter-harmonics":
        try:
            return Step("harmonics", {"degree": int(str(text))})
        except ValueError:
            raise InputError(f"{option} {text}: expected an SH degree 0, 1, 2 or 3") from None
    if option == "--decimate":
        return Step("decimate", _amount(option, text, "count"))
    raise InputError(f"unknown filter option {option}")


def _numbers(option: str, text, counts: tuple, what: str) -> list[float]:
    from ..errors import InputError

    try:
        values = [float(part) for part in str(text).split(",")]
    except ValueError:
        values = []
    if len(values) not in counts:
        raise InputError(f"{option} {text}: expected {what}")
    return values


def _amount(option: str, text, what: str) -> dict:
    """{"percent": p} for "p%", else {"count": n} or {"max_size": s}."""
    from ..errors import InputError

    value = str(text).strip()
    try:
        if value.endswith("%"):
            return {"percent": float(value[:-1])}
        return {"count": int(value)} if what == "count" else {"max_size": float(value)}
    except ValueError:
        raise InputError(f"{option} {text}: expected a {what} or a percentage such as 50%") from None
