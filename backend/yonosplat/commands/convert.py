"""`yonosplat convert IN OUT`: one Gaussian splat file format to another."""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def register(subparsers) -> None:
    from ..io.formats import all_extensions

    p = subparsers.add_parser(
        "convert", help="convert a Gaussian splat file between formats",
        description="Convert between Gaussian splat formats; the format comes from each file's extension "
                    f"({', '.join(all_extensions())}; a .ply that holds a compressed PLY is recognised by its "
                    "header). Says what the target format quantises or drops.")
    p.add_argument("input", type=Path, help="the splat file to read")
    p.add_argument("output", type=Path, help="the file to write (its extension picks the format)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..io.formats import check_conversion, read_splats, write_splats

    check_conversion(args.input, args.output)
    start = time.perf_counter()
    scene = read_splats(args.input)
    report = write_splats(args.output, scene)
    seconds = time.perf_counter() - start
    print(f"{scene.num_gaussians:,} Gaussians (SH degree {scene.sh_degree}) -> {args.output} "
          f"({report['format']}, {args.output.stat().st_size / 2**20:.2f} MiB, {seconds:.2f} s)")
    if report["quantised"]:
        print(f"note: {report['quantised']}")
    return 0
