"""The web's splat formats, SOG and glTF with KHR_gaussian_splatting, and the one format
registry every tool is made from.

Judged by readers and writers nobody here wrote: PlayCanvas splat-transform (SOG both ways,
its .glb) and the Khronos glTF validator (tools/setup_node.sh installs both, pinned; a
missing install fails these tests). Files are compared through renders against the source.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from splat_render import arrays_of, look_at_origin, psnr, render
from test_formats import NODE_BIN, REPO, covariances, scene, splat_transform

from yonosplat.errors import InputError
from yonosplat.io.formats import FORMATS, REGISTRY, format_of, format_table, read_splats, stem_of, write_splats
from yonosplat.io.ply import write_ply

VALIDATOR = REPO / ".node" / "node_modules" / "gltf-validator"
COUNT = 2000


def source(tmp_path, degree) -> Path:
    path = tmp_path / f"source{degree}.ply"
    write_ply(path, scene(count=COUNT, degree=degree))
    return path


def image_psnr(cloud, reference) -> float:
    c2w, K = look_at_origin()
    return psnr(render(cloud, c2w, K), render(reference, c2w, K))


# ------------------------------------------------------------------ the registry

def test_the_readme_table_is_the_registrys():
    assert format_table() in (REPO / "README.md").read_text(), \
        "README.md's format table differs from yonosplat.io.formats.format_table(); paste its output"


def test_every_entry_names_a_reader_a_writer_and_unique_endings():
    endings = [ending for entry in REGISTRY for ending in entry.extensions]
    assert len(endings) == len(set(endings))
    assert len({entry.operator_key for entry in REGISTRY}) == len(REGISTRY)
    for entry in REGISTRY:
        from yonosplat.io import formats

        assert callable(formats._function(entry.reader)) and callable(formats._function(entry.writer)), entry.key
        assert format_of(f"scene{entry.extension}") is entry
    assert format_of("a/b/scene.compressed.ply").key == "compressed-ply" and format_of("x/META.JSON").key == "sog"
    assert stem_of("a/scene.compressed.ply") == "scene" and stem_of("folder/meta.json") == "folder"


def test_reconstruct_and_convert_offer_every_registered_format():
    from yonosplat.cli import build_parser

    parser = build_parser()
    reconstruct = next(action for action in parser._subparsers._group_actions[0].choices["reconstruct"]._actions
                       if action.dest == "format")
    assert list(reconstruct.choices) == list(FORMATS)
    convert = parser._subparsers._group_actions[0].choices["convert"].description
    assert all(entry.extension in convert for entry in REGISTRY)


ADDON_OPERATORS = """
import json, sys
sys.path[:0] = [sys.argv[1], sys.argv[1] + "/backend"]
import bpy
import yonosplat_addon
from yonosplat_addon import ops_io
yonosplat_addon.register()
print(json.dumps({"operators": sorted(op for op in dir(bpy.ops.yonosplat) if op.startswith(("import_", "export_"))),
                  "torch": "torch" in sys.modules,
                  "globs": {cls.bl_idname: cls.__annotations__["filter_glob"].keywords["default"]
                            for cls in ops_io.SPLAT_OPERATORS}}))
"""


def test_the_addons_import_and_export_operators_are_the_registrys(tmp_path, run_bpy):
    script = tmp_path / "operators.py"
    script.write_text(ADDON_OPERATORS)
    done = run_bpy(script, str(REPO), timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    found = json.loads(done.stdout.strip().splitlines()[-1])
    expected = sorted(f"{way}_{entry.operator_key}" for entry in REGISTRY for way in ("import", "export"))
    assert found["operators"] == sorted(expected + ["import_cameras", "export_cameras"])
    assert not found["torch"]
    assert found["globs"]["yonosplat.import_sog"] == "*.sog;meta.json"
    assert found["globs"]["yonosplat.import_gltf"] == "*.glb;*.gltf"


def test_render_reads_every_registered_format(tmp_path, capsys):
    """`yonosplat render` of each format's file of one scene: the frames agree with the
    PLY's within what each format quantises (.splat drops the SH bands)."""
    from PIL import Image

    from yonosplat.cli import main as cli_main
    from yonosplat.io.cameras import write_transforms

    c2w, K = look_at_origin(size=(48, 36), focal=45.0)
    write_transforms(tmp_path / "cams.json", c2w[None], K[None], np.array([[48, 36]]), ["view.png"])
    cloud = scene(count=400, degree=1)
    frames = {}
    for entry in REGISTRY:
        path = tmp_path / f"scene{entry.extension}"
        if entry.key == "sog" and entry.extension == "meta.json":
            continue
        write_splats(path, cloud)
        out = tmp_path / entry.key
        assert cli_main(["render", "--ply", str(path), "--cameras", str(tmp_path / "cams.json"), "--out", str(out),
                         "--device", "cpu"]) == 0, capsys.readouterr().err
        frames[entry.key] = np.asarray(Image.open(out / "view.png"), dtype=np.float64) / 255.0
    assert set(frames) == set(FORMATS)
    assert frames["ply"].mean() > 0.05
    for key, frame in frames.items():
        assert psnr(frame, frames["ply"]) >= (25.0 if key == "splat" else 38.0), key


# ------------------------------------------------------------------ SOG

def test_sog_round_trip_stays_within_its_quantisation(tmp_path):
    original = scene(count=COUNT, degree=3)
    report = write_splats(tmp_path / "s.sog", original)
    back = read_splats(tmp_path / "s.sog")
    assert "palette of 1,024 entries" in report["quantised"] and back.sh.shape == original.sh.shape
    # The file holds the splats in Morton order.
    from yonosplat.io.sog import morton_order

    a, b = arrays_of(original[morton_order(original.means)]), arrays_of(back)
    # 16 bits of log(|x| + 1) over [-log 2, log 2], and d/dv of exp(v) - 1 is at most 2 there.
    assert np.abs(a["means"] - b["means"]).max() <= 2 * np.log(2) / 65535 + 1e-6
    assert np.abs(a["opacities"] - b["opacities"]).max() <= 0.5 / 255 + 1e-6
    assert np.abs(np.log(a["scales"] / b["scales"])).max() < 0.02  # 256 log scales over log(0.01)..log(0.06)
    dot = np.abs(np.sum(a["rotations"] * b["rotations"], axis=1))
    assert (1 - dot).max() < 2e-4  # 8 bits a component of the three smaller ones
    assert np.abs(a["sh"][:, 0] - b["sh"][:, 0]).max() < 3 / 255 / 0.2820948  # within 3/255 of the base colour
    assert image_psnr(back, original) >= 28.0


def test_sog_folder_and_bundle_hold_the_same_splats(tmp_path):
    original = scene(count=COUNT, degree=1)
    write_splats(tmp_path / "bundle.sog", original)
    write_splats(tmp_path / "folder" / "meta.json", original)
    with zipfile.ZipFile(tmp_path / "bundle.sog") as bundle:
        names = sorted(bundle.namelist())
    assert names == sorted(p.name for p in (tmp_path / "folder").iterdir())
    for key, values in arrays_of(read_splats(tmp_path / "bundle.sog")).items():
        np.testing.assert_array_equal(arrays_of(read_splats(tmp_path / "folder" / "meta.json"))[key], values)


def test_the_same_splats_make_the_same_sog_file(tmp_path):
    # Zip entries carry a date: stamped from the clock, two writes a second apart would differ.
    original = scene(count=COUNT, degree=1)
    write_splats(tmp_path / "a.sog", original)
    time.sleep(2.1)  # past zip's 2-second date resolution
    write_splats(tmp_path / "b.sog", original)
    assert (tmp_path / "a.sog").read_bytes() == (tmp_path / "b.sog").read_bytes()


@pytest.mark.parametrize("degree", [0, 3])
def test_sog_agrees_with_splat_transform_both_ways(tmp_path, degree):
    """Each path within 1 dB of splat-transform's own SOG round trip, and our file at most 1.1x its size."""
    ply = source(tmp_path, degree)
    original = read_splats(ply)
    write_splats(tmp_path / "ours.sog", original)
    splat_transform("-g", "cpu", str(ply), str(tmp_path / "theirs.sog"))
    splat_transform(str(tmp_path / "ours.sog"), str(tmp_path / "ours_by_them.ply"))
    splat_transform(str(tmp_path / "theirs.sog"), str(tmp_path / "theirs_by_them.ply"))
    baseline = image_psnr(read_splats(tmp_path / "theirs_by_them.ply"), original)
    paths = {"ours read by us": read_splats(tmp_path / "ours.sog"),
             "ours read by splat-transform": read_splats(tmp_path / "ours_by_them.ply"),
             "theirs read by us": read_splats(tmp_path / "theirs.sog")}
    figures = {label: image_psnr(cloud, original) for label, cloud in paths.items()}
    size, their_size = (tmp_path / "ours.sog").stat().st_size, (tmp_path / "theirs.sog").stat().st_size
    print(f"SOG, SH degree {degree}, {COUNT:,} splats: splat-transform's own round trip {baseline:.1f} dB; "
          + "; ".join(f"{label} {value:.1f} dB" for label, value in figures.items())
          + f"; size {size:,} vs {their_size:,} bytes ({size / their_size:.3f}x)")
    for label, cloud in paths.items():
        assert cloud.num_gaussians == COUNT and cloud.sh_degree == degree, label
        assert figures[label] >= baseline - 1.0, (label, figures[label], baseline)
    # Both readers decode our file to the same numbers (their PLY keeps our order).
    ours, theirs = arrays_of(paths["ours read by us"]), arrays_of(paths["ours read by splat-transform"])
    np.testing.assert_allclose(theirs["means"], ours["means"], atol=1e-5)
    np.testing.assert_allclose(covariances(theirs), covariances(ours), atol=1e-6)
    np.testing.assert_allclose(theirs["sh"], ours["sh"], atol=1e-4)
    assert size <= 1.1 * their_size, (size, their_size)


def _sog_members(path: Path) -> dict:
    with zipfile.ZipFile(path) as bundle:
        return {name: bundle.read(name) for name in bundle.namelist()}


def _sog_with(path: Path, members: dict) -> Path:
    with zipfile.ZipFile(path, "w") as bundle:
        for name, data in members.items():
            bundle.writestr(name, data)
    return path


def _webp(pixels: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(pixels, "RGBA").save(buffer, "WEBP", lossless=True, exact=True)
    return buffer.getvalue()


def _decoded(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.array(Image.open(io.BytesIO(data)).convert("RGBA"))


def test_bad_sog_files_get_one_clear_line(tmp_path):
    good = tmp_path / "good.sog"
    write_splats(good, scene(count=600, degree=1))
    members = _sog_members(good)
    meta = json.loads(members["meta.json"])
    cases = {}
    cases["no_meta"] = ({k: v for k, v in members.items() if k != "meta.json"}, "holds no meta.json")
    small = _decoded(members["means_l.webp"])[:4, :4]
    cases["small_webp"] = ({**members, "means_l.webp": _webp(np.ascontiguousarray(small))},
                           "means_l.webp is 4x4 pixels, too small for 600 splats")
    short = dict(meta, scales=dict(meta["scales"], codebook=meta["scales"]["codebook"][:10]))
    cases["codebook"] = ({**members, "meta.json": json.dumps(short).encode()},
                         r"scales codebook index \d+ is out of range \(the codebook has 10 entries\)")
    fewer = dict(meta, shN=dict(meta["shN"], count=3))
    cases["palette"] = ({**members, "meta.json": json.dumps(fewer).encode()},
                        r"shN palette index \d+ at splat \d+ is out of range \(the palette has 3 entries\)")
    cases["missing_image"] = ({k: v for k, v in members.items() if k != "quats.webp"},
                              "names quats.webp, which the bundle does not hold")
    cases["version"] = ({**members, "meta.json": json.dumps({k: v for k, v in meta.items() if k != "version"})
                         .encode()}, r"no version \(SOG version 1\)")
    for name, (content, message) in cases.items():
        path = _sog_with(tmp_path / f"{name}.sog", content)
        with pytest.raises(InputError, match=f"{name}.sog: .*{message}"):
            read_splats(path)
    (tmp_path / "text.sog").write_text("not a zip")
    with pytest.raises(InputError, match="text.sog: not a zip file"):
        read_splats(tmp_path / "text.sog")


def test_convert_of_a_bad_sog_writes_nothing(tmp_path):
    import sys

    (tmp_path / "broken.sog").write_bytes(b"PK\x03\x04 truncated zip")
    done = subprocess.run([sys.executable, "-m", "yonosplat.cli", "convert", str(tmp_path / "broken.sog"),
                           str(tmp_path / "out.ply")], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "broken.sog: not a zip file" in done.stderr
    assert done.stderr.strip().count("\n") == 0 and not (tmp_path / "out.ply").exists()


# ------------------------------------------------------------------ glTF

def validate(path: Path) -> dict:
    if not (VALIDATOR / "package.json").is_file():
        pytest.fail(f"the Khronos glTF validator is not installed in {VALIDATOR}: run 'bash tools/setup_node.sh'")
    done = subprocess.run([str(NODE_BIN / "node"), str(Path(__file__).with_name("gltf_validate.cjs")), str(VALIDATOR),
                           str(path)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def errors_of(report: dict) -> list[dict]:
    return [m for m in report["issues"]["messages"] if m["severity"] == 0]


@pytest.mark.parametrize("extension", [".glb", ".gltf"])
def test_our_gltf_passes_the_khronos_validator(tmp_path, extension):
    """It does not know the extension, so it calls each KHR_gaussian_splatting:* attribute
    invalid, and nothing else: 4 + 15 such names at SH degree 3."""
    path = tmp_path / f"ours{extension}"
    write_splats(path, scene(count=COUNT, degree=3))
    report = validate(path)
    errors = errors_of(report)
    print(f"Khronos validator on our {extension}: {len(errors)} errors, codes {sorted({m['code'] for m in errors})}, "
          f"{report['issues']['numWarnings']} warnings")
    assert {m["code"] for m in errors} == {"MESH_PRIMITIVE_INVALID_ATTRIBUTE"}, errors
    assert len(errors) == 19 and all("KHR_gaussian_splatting:" in m["pointer"] for m in errors), errors
    assert report["issues"]["numWarnings"] == 0, report["issues"]["messages"]


def test_gltf_round_trip_is_lossless_and_reads_like_the_source(tmp_path):
    original = read_splats(source(tmp_path, 3))
    for extension in (".glb", ".gltf"):
        write_splats(tmp_path / f"ours{extension}", original)
        back = arrays_of(read_splats(tmp_path / f"ours{extension}"))
        reference = arrays_of(original)
        for key in ("means", "scales", "opacities", "sh"):
            np.testing.assert_allclose(back[key], reference[key], atol=1e-6, err_msg=f"{extension} {key}")
        np.testing.assert_allclose(covariances(back), covariances(reference), atol=1e-9)
    assert (tmp_path / "ours.bin").is_file()


def test_we_read_splat_transforms_glb_and_write_the_same_primitive(tmp_path):
    ply = source(tmp_path, 3)
    original = read_splats(ply)
    splat_transform(str(ply), str(tmp_path / "theirs.glb"))
    theirs_read = image_psnr(read_splats(tmp_path / "theirs.glb"), original)
    print(f"splat-transform's .glb read by us: {theirs_read:.1f} dB against the source")
    assert theirs_read >= 60.0
    write_splats(tmp_path / "ours.glb", original)

    def primitive(path):
        from yonosplat.io.gltf import _parse_glb

        document, _ = _parse_glb(path, path.read_bytes())
        attributes = document["meshes"][0]["primitives"][0]["attributes"]
        return {name: (document["accessors"][i]["type"], document["accessors"][i]["componentType"],
                       document["accessors"][i].get("normalized", False), document["accessors"][i]["count"])
                for name, i in attributes.items()}, document["meshes"][0]["primitives"][0]["extensions"]

    ours, theirs = primitive(tmp_path / "ours.glb"), primitive(tmp_path / "theirs.glb")
    assert ours == theirs
    # splat-transform's validator report has the same 19 errors as ours.
    print(f"attributes (type, componentType, normalized, count) equal to splat-transform's: {ours == theirs}; "
          f"validator errors on theirs: {len(errors_of(validate(tmp_path / 'theirs.glb')))}")
    assert sorted(m["pointer"] for m in errors_of(validate(tmp_path / "theirs.glb"))) == \
        sorted(m["pointer"] for m in errors_of(validate(tmp_path / "ours.glb")))


def test_gltf_node_transforms_apply(tmp_path):
    """A node's translation and rotation move the splats, as the glTF scene shows them."""
    original = scene(count=300, degree=2)
    write_splats(tmp_path / "plain.gltf", original)
    document = json.loads((tmp_path / "plain.gltf").read_text())
    angle = 0.7
    document["nodes"][0].update(translation=[0.5, -0.25, 2.0],
                                rotation=[0.0, np.sin(angle / 2), 0.0, np.cos(angle / 2)])
    (tmp_path / "moved.gltf").write_text(json.dumps(document))
    # The node acts in glTF axes: a turn about glTF's y is one about -y in PLY axes, and the
    # translation's x and y change sign.
    c, s = np.cos(angle), np.sin(angle)
    matrix = np.eye(4)
    matrix[:3, :3] = [[c, 0, -s], [0, 1, 0], [s, 0, c]]
    matrix[:3, 3] = [-0.5, 0.25, 2.0]
    expected = arrays_of(read_splats(tmp_path / "plain.gltf").transformed(matrix))
    moved = arrays_of(read_splats(tmp_path / "moved.gltf"))
    np.testing.assert_allclose(moved["means"], expected["means"], atol=1e-5)
    np.testing.assert_allclose(covariances(moved), covariances(expected), atol=1e-6)
    np.testing.assert_allclose(moved["sh"], expected["sh"], atol=1e-5)


def test_bad_gltf_files_get_one_clear_line(tmp_path):
    write_splats(tmp_path / "good.gltf", scene(count=50, degree=1))
    document = json.loads((tmp_path / "good.gltf").read_text())
    attributes = document["meshes"][0]["primitives"][0]["attributes"]

    def variant(name, change):
        changed = json.loads(json.dumps(document))
        change(changed)
        (tmp_path / f"{name}.gltf").write_text(json.dumps(changed))
        return tmp_path / f"{name}.gltf"

    def drop_extension(d):
        del d["meshes"][0]["primitives"][0]["extensions"]

    def wrong_type(d):
        d["accessors"][attributes["KHR_gaussian_splatting:SCALE"]]["type"] = "VEC4"

    def wrong_count(d):
        d["accessors"][attributes["KHR_gaussian_splatting:OPACITY"]]["count"] = 49

    def missing_buffer(d):
        d["buffers"][0]["uri"] = "elsewhere.bin"

    cases = {"no_extension": (drop_extension, "no mesh primitive has the KHR_gaussian_splatting extension"),
             "wrong_type": (wrong_type, r"accessor \d+ \(KHR_gaussian_splatting:SCALE\) is VEC4 of float; the "
                                        "extension wants VEC3"),
             "wrong_count": (wrong_count, r"accessor \d+ \(KHR_gaussian_splatting:OPACITY\) has 49 elements, "
                                          "POSITION has 50"),
             "missing_buffer": (missing_buffer, "buffer 0 is in elsewhere.bin, which is missing")}
    for name, (change, message) in cases.items():
        with pytest.raises(InputError, match=f"{name}.gltf: {message}"):
            read_splats(variant(name, change))
    raw = (tmp_path / "good.bin").read_bytes()
    (tmp_path / "good.bin").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(InputError, match="good.gltf: buffer 0 holds .* promised; it is truncated"):
        read_splats(tmp_path / "good.gltf")
    (tmp_path / "garbage.glb").write_bytes(b"not a glb at all")
    with pytest.raises(InputError, match="garbage.glb: neither a .glb"):
        read_splats(tmp_path / "garbage.glb")
    assert not (tmp_path / "nothing.ply").exists()
