"""The README's picture: one of the demo's photos beside Blender's render of the splats.

Run after the demo (tools/setup.sh, or `yonosplat demo`), which writes out/demo:
    .venv/bin/python tools/make_demo_picture.py [out/demo] [docs/images/demo.png]
The render is the demo's own Cycles render of the splat object from the first camera;
its PSNR against the backend rasterizer is in out/demo/demo.json.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from PIL import Image, ImageDraw

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO / "backend" / "yonosplat" / "assets" / "samples" / "scene"


def make_picture(demo: Path, target: Path) -> Path:
    summary = json.loads((demo / "demo.json").read_text())
    render = Image.open(demo / "render.png").convert("RGB")
    photo = Image.open(sorted(SAMPLES.glob("*.jpg"))[0]).convert("RGB").resize(render.size, Image.LANCZOS)
    caption = 18
    picture = Image.new("RGB", (render.width * 2 + 4, render.height + caption), "white")
    picture.paste(photo, (0, caption))
    picture.paste(render, (render.width + 4, caption))
    draw = ImageDraw.Draw(picture)
    draw.text((4, 3), "input photo (1 of 6)", fill="black")
    draw.text((render.width + 8, 3), f"Blender Cycles: the bundled smoke-test model, {summary['gaussians']:,} splats", fill="black")
    target.parent.mkdir(parents=True, exist_ok=True)
    partial = target.with_name(target.name + ".partial")
    picture.save(partial, format="PNG", optimize=True)
    partial.replace(target)
    return target


if __name__ == "__main__":
    demo = Path(sys.argv[1]) if len(sys.argv) > 1 else REPO / "out" / "demo"
    target = Path(sys.argv[2]) if len(sys.argv) > 2 else REPO / "docs" / "images" / "demo.png"
    print(make_picture(demo, target))
