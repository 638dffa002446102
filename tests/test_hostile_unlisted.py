"""Hostile input, the rerun's new cases (issue 26): faults of the same eight classes that the
issue does not list, tried the way test_hostile_input.py tries the listed ones. Each case
names the mechanism it checks: a frame cut anywhere, a header that disagrees with itself,
a format's own structure of the wrong type, a file that is not a file, a writer of the newer
formats, a camera that is not rigid, an --out that cannot be a folder, an option that is NaN,
and every message on one line.
"""

from __future__ import annotations

import io
import json
import os
import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from test_edges import IMAGES, one_line_error, yonosplat
from test_hostile_input import WORKER, _frame, _scene, _transforms, _write

from yonosplat.errors import InputError
from yonosplat.worker import protocol

# =============================================================================== 1: worker frames


def _handshake() -> bytes:
    return _frame({"type": "handshake", "id": 3, "protocol_version": 1})


# Frames cut or mangled in each part (fixed header, JSON header, size table, payload), then EOF.
CUT_FRAMES = {
    "fixed header cut after 7 bytes": _handshake()[:7],
    "JSON header cut short": _frame(b'{"type": "handshake", "id": 3}')[:16 + 9],
    "size table cut short": _frame({"type": "reconstruct", "id": 3, "names": ["a", "b"]}, (3, 3))[:-5],
    "payload cut short": _frame({"type": "reconstruct", "id": 3, "names": ["a"], "blobs": [0]}, (100,)) + b"abc",
    "not a worker frame": b"GET / HTTP/1.1\r\nHost: x\r\n\r\n",
    "protocol version 999": _frame({"type": "handshake", "id": 3}, version=999),
    "JSON header of 4 GiB announced": struct.pack("<4sHHII", protocol.MAGIC, protocol.PROTOCOL_VERSION, 0,
                                                  2**32 - 1, 0),
    "4 billion payloads announced": struct.pack("<4sHHII", protocol.MAGIC, protocol.PROTOCOL_VERSION, 0, 2,
                                                2**32 - 1) + b"{}",
}


@pytest.mark.parametrize("case", sorted(CUT_FRAMES))
def test_a_frame_cut_or_mangled_anywhere_gets_an_error_frame_and_a_clean_stop(case):
    worker = subprocess.Popen(WORKER, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert protocol.read_message(worker.stdout).type == protocol.HELLO
        worker.stdin.write(CUT_FRAMES[case])
        worker.stdin.close()  # EOF right after the bad bytes
        worker.stdin = None  # (communicate would flush it)
        out, err = worker.communicate(timeout=120)
    finally:
        worker.kill()
    stream, frames = io.BytesIO(out), []
    while (message := protocol.read_message(stream)) is not None:
        frames.append(message)
    assert [m.type for m in frames] == [protocol.ERROR], (case, frames)  # one error frame, no crash
    assert frames[0].get("fatal") and "\n" not in frames[0].get("message")
    assert worker.returncode == 3, (case, err.decode())  # out of step: the worker says so and stops
    lines = [line for line in err.decode().splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err.decode(), err.decode()


# =============================================================================== 3: headers that lie


def _compressed_with_chunks(tmp_path: Path, chunks: int) -> Path:
    """A 600-splat compressed PLY (3 chunks) whose chunk count says ``chunks``, with a body
    that holds exactly that many chunk rows: the sizes agree, the counts do not."""
    raw = _write(tmp_path / "good.compressed.ply", _scene(600)).read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode()
    chunk_block = header.split("element chunk")[1].split("element vertex")[0]
    row = 4 * sum(1 for line in chunk_block.splitlines() if line.startswith("property"))
    body = raw[end:]
    rows = body[:3 * row]
    body = (rows + rows)[:chunks * row] + body[3 * row:]
    path = tmp_path / "lying.compressed.ply"
    path.write_bytes(header.replace("element chunk 3\n", f"element chunk {chunks}\n").encode() + body)
    return path


@pytest.mark.parametrize("chunks", [0, 2, 4, 6])
def test_a_compressed_ply_whose_chunks_disagree_with_its_vertices_is_named(tmp_path, chunks):
    from yonosplat.io.formats import read_splats

    with pytest.raises(InputError, match="lying.compressed.ply") as caught:
        read_splats(_compressed_with_chunks(tmp_path, chunks))
    assert f"{chunks} chunks for 600 splats" in str(caught.value)


@pytest.mark.parametrize("size", [1, 31, 33, 32 * 7 - 1, 32 * 7 + 31])
def test_splat_files_whose_size_is_not_a_multiple_of_32_are_named(tmp_path, size):
    from yonosplat.io.formats import read_splats

    raw = _write(tmp_path / "good.splat", _scene(10)).read_bytes() * 2
    path = tmp_path / "odd.splat"
    path.write_bytes(raw[:size])
    with pytest.raises(InputError, match="odd.splat") as caught:
        read_splats(path)
    assert f"{size:,} bytes is not a whole number of 32-byte" in str(caught.value)


def _sog_members(tmp_path: Path) -> dict:
    with zipfile.ZipFile(_write(tmp_path / "good.sog", _scene(600, degree=2))) as bundle:
        return {name: bundle.read(name) for name in bundle.namelist()}


def _sog(tmp_path: Path, members: dict, meta_change=None) -> Path:
    members = dict(members)
    if meta_change:
        meta = json.loads(members["meta.json"])
        meta_change(meta)
        members["meta.json"] = json.dumps(meta).encode()
    path = tmp_path / "hostile.sog"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as bundle:
        for name, data in members.items():
            bundle.writestr(name, data)
    return path


def _webp_claiming(width: int, height: int) -> bytes:
    """A lossless WebP header that claims ``width`` x ``height`` pixels, with no image behind it."""
    bits = (width - 1) | ((height - 1) << 14) | (1 << 28)
    chunk = b"\x2f" + struct.pack("<I", bits) + bytes(20)
    return b"RIFF" + struct.pack("<I", 12 + len(chunk)) + b"WEBP" + b"VP8L" + struct.pack("<I", len(chunk)) + chunk


SOG_CASES = {
    "codebook of strings": (lambda m: m["scales"].update(codebook=["a"] * 256), None, "scales.codebook"),
    "codebook of lists": (lambda m: m["sh0"].update(codebook=[[1, 2]] * 256), None, "sh0.codebook"),
    "codebook of booleans": (lambda m: m["scales"].update(codebook=[True] * 256), None, "scales.codebook"),
    "mins of strings": (lambda m: m["means"].update(mins=["a", 1, 2]), None, "means.mins"),
    "a WebP claiming 16383x16383 pixels": (None, ("means_l.webp", _webp_claiming(16383, 16383)), "means_l.webp"),
    "a PNG in place of a WebP": (None, ("quats.webp", None), "is a PNG image, not WebP; the file is corrupt"),
}


@pytest.mark.parametrize("case", sorted(SOG_CASES))
def test_sog_bundles_of_the_wrong_structure_are_named(tmp_path, case):
    from PIL import Image

    from yonosplat.io.formats import read_splats

    change, member, fragment = SOG_CASES[case]
    members = _sog_members(tmp_path)
    if member:
        name, data = member
        if data is None:
            buffer = io.BytesIO()
            Image.new("RGBA", (28, 24)).save(buffer, "PNG")
            data = buffer.getvalue()
        members[name] = data
    with pytest.raises(InputError, match="hostile.sog") as caught:
        read_splats(_sog(tmp_path, members, change))
    message = str(caught.value)
    assert fragment in message and message.count("the file is corrupt") == 1, message


def test_a_sog_zip_bomb_is_refused_before_it_is_unpacked(tmp_path):
    members = _sog_members(tmp_path)
    members["meta.json"] += b" " * (300 << 20)  # 300 MiB of spaces, a few hundred KiB packed
    path = _sog(tmp_path, members)
    assert path.stat().st_size < 2 << 20
    # The child's own peak (VmHWM): ru_maxrss would carry this test process's peak over the exec.
    script = ("from yonosplat.io.formats import read_splats\n"
              f"try:\n    read_splats({str(path)!r})\nexcept Exception as exc:\n    print(type(exc).__name__, exc)\n"
              "peak = [line for line in open('/proc/self/status') if line.startswith('VmHWM')][0]\n"
              "print(int(peak.split()[1]) // 1024)")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    error, peak_mib = done.stdout.strip().splitlines()
    assert error.startswith("InputError") and "hostile.sog: meta.json would unpack" in error, error
    assert int(peak_mib) < 250, f"{peak_mib} MiB to refuse a {path.stat().st_size:,}-byte file"


def _glb_document(tmp_path: Path) -> tuple[dict, bytes]:
    raw = _write(tmp_path / "good.glb", _scene(300)).read_bytes()
    length = struct.unpack_from("<I", raw, 12)[0]
    return json.loads(raw[20:20 + length]), raw[20 + length:]


def _glb(tmp_path: Path, document: dict, binary: bytes) -> Path:
    text = json.dumps(document).encode()
    text += b" " * (-len(text) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text + binary
    path = tmp_path / "hostile.glb"
    path.write_bytes(struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body)
    return path


def _set(*keys_and_value):
    """A change that sets document[k1][k2]... = value (the last argument)."""
    *keys, value = keys_and_value

    def change(document):
        target = document
        for key in keys[:-1]:
            target = target[key]
        target[keys[-1]] = value
    return change


GLTF_CASES = {
    "asset a string": (_set("asset", "2.0"), "asset.version"),
    "a node that is a number": (_set("nodes", [5]), "nodes[0] should be an object"),
    "children of strings": (_set("nodes", 0, "children", ["1"]), "nodes[0].children"),
    "a node matrix of 3 numbers": (_set("nodes", 0, "matrix", [1, 2, 3]), "nodes[0].matrix should be 16"),
    "a node rotation of 3 numbers": (_set("nodes", 0, "rotation", [0, 0, 1]), "nodes[0].rotation should be 4"),
    "a node scale of zeros": (_set("nodes", 0, "scale", [0, 0, 0]), "is not invertible"),
    "a mesh index that is text": (_set("nodes", 0, "mesh", "0"), "nodes[0].mesh"),
    "a negative accessor count": (lambda d: [a.update(count=-5) for a in d["accessors"]], "accessors[0].count"),
    "a fractional accessor count": (lambda d: [a.update(count=300.0) for a in d["accessors"]], "accessors[0].count"),
    "a negative byteOffset": (_set("accessors", 0, "byteOffset", -64), "accessors[0].byteOffset"),
    "a byteStride of 1": (_set("bufferViews", 0, "byteStride", 1), "bufferViews[0].byteStride"),
    "a negative byteStride": (_set("bufferViews", 0, "byteStride", -12), "bufferViews[0].byteStride"),
    "accessors an object": (_set("accessors", {"0": 1}), "accessors should be a list"),
    "attributes a list": (_set("meshes", 0, "primitives", 0, "attributes", [1]), "attributes"),
    "the extension a list": (_set("meshes", 0, "primitives", 0, "extensions", "KHR_gaussian_splatting", [1]),
                             "extensions"),
    "mode as text": (_set("meshes", 0, "primitives", 0, "mode", "0"), "mode should be a whole number"),
    "a buffer that is a number": (_set("buffers", [5]), "buffers[0] should be an object"),
    "a scene index past the end": (_set("scene", 10**9), "scene should be the index"),
    "normalized as text": (_set("accessors", 0, "normalized", "yes"), "normalized should be true or false"),
    "extensionsRequired a string": (_set("extensionsRequired", "KHR_draco_mesh_compression"), "extensionsRequired"),
}


@pytest.mark.parametrize("case", sorted(GLTF_CASES))
def test_gltf_fields_of_the_wrong_type_or_range_are_named(tmp_path, case):
    from yonosplat.io.formats import read_splats

    change, fragment = GLTF_CASES[case]
    document, binary = _glb_document(tmp_path)
    if not document.get("nodes"):
        pytest.fail("our .glb has no node to edit")
    change(document)
    with pytest.raises(InputError, match="hostile.glb") as caught:
        read_splats(_glb(tmp_path, document, binary))
    assert fragment in str(caught.value), str(caught.value)


def test_gltf_json_nested_a_hundred_thousand_deep_is_one_line(tmp_path):
    path = tmp_path / "deep.gltf"
    path.write_bytes(b'{"asset": {"version": "2.0"}, "x": ' + b"[" * 100_000 + b"]" * 100_000 + b"}")
    one_line_error(yonosplat("convert", str(path), str(tmp_path / "out.ply")), "deep.gltf", "nested too deeply")
    assert not (tmp_path / "out.ply").exists()


def test_a_big_endian_ply_of_garbage_is_one_line_without_warnings(tmp_path):
    raw = _write(tmp_path / "good.ply").read_bytes()
    path = tmp_path / "swapped.ply"
    path.write_bytes(raw.replace(b"binary_little_endian", b"binary_big_endian", 1))  # the bytes read swapped
    done = yonosplat("convert", str(path), str(tmp_path / "out.spz"))
    one_line_error(done, "swapped.ply", "NaN or infinite")
    assert "warning" not in done.stderr


# =============================================================================== 4: writers


@pytest.mark.parametrize("attribute, value", [("means", np.nan), ("scales", -0.5), ("sh", np.inf),
                                              ("rotations", np.nan), ("opacities", np.nan)])
@pytest.mark.parametrize("extension", [".sog", ".glb", ".gltf"])
def test_the_web_format_writers_refuse_what_no_reader_accepts(tmp_path, attribute, value, extension):
    from yonosplat.io.formats import write_splats

    scene = _scene(300, degree=2)
    getattr(scene, attribute)[7] = value
    with pytest.raises(InputError, match=f"out{extension}: cannot write") as caught:
        write_splats(tmp_path / f"out{extension}", scene)
    assert "Gaussian 7" in str(caught.value) and not list(tmp_path.iterdir())


# =============================================================================== 5: cameras


@pytest.mark.parametrize("matrix, fragment", [
    (np.diag([1.0, 1.0, -1.0, 1.0]), "det -1"),  # a mirror: orthogonal but not a rotation
    (np.array([[1, 0.5, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), "not a rigid"),  # a shear
    (np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1.0]]), "not a rigid"),  # not 0 0 0 1 below
    (np.array([[1, 0, 0, np.nan], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), "NaN"),
])
def test_non_rigid_or_nan_camera_poses_are_named_by_frame(tmp_path, matrix, fragment):
    from yonosplat.io.cameras import read_transforms

    with pytest.raises(InputError, match=r"cams.json, frame 1 \(view_03.jpg\)") as caught:
        read_transforms(_transforms(tmp_path, {"transform_matrix": matrix.tolist()}))
    assert fragment in str(caught.value)


@pytest.mark.parametrize("text", ["1e400", "-1e400", "NaN"])
def test_an_image_size_beyond_any_number_is_named(tmp_path, text):
    from yonosplat.io.cameras import read_transforms

    path = _transforms(tmp_path)
    path.write_text(path.read_text().replace('"w": 320', f'"w": {text}'))  # JSON's 1e400 reads as infinity
    with pytest.raises(InputError, match="cams.json") as caught:
        read_transforms(path)
    assert "image size w=" in str(caught.value)


# =============================================================================== 6: inputs and outputs


def test_an_out_that_is_a_file_fails_before_the_work(tmp_path):
    blocker = tmp_path / "taken"
    blocker.write_text("mine")
    one_line_error(yonosplat("reconstruct", *IMAGES, "--preset", "tiny", "--out", str(blocker)), "taken",
                   "a file of that name is in the way")
    ply = _write(tmp_path / "scene.ply")
    one_line_error(yonosplat("convert", str(ply), str(blocker / "out.spz")), "taken")
    assert blocker.read_text() == "mine"


def test_pipes_and_symlink_loops_as_inputs_are_one_line_and_never_hang(tmp_path):
    os.mkfifo(tmp_path / "pipe.ply")
    os.mkfifo(tmp_path / "pipe.jpg")
    (tmp_path / "loop.ply").symlink_to(tmp_path / "loop.ply")
    (tmp_path / "loop_folder").symlink_to(tmp_path / "loop_folder")
    for args, fragments in ((("convert", "pipe.ply", "out.spz"), ("pipe.ply", "not a regular file")),
                            (("convert", "loop.ply", "out.spz"), ("loop.ply", "loop of symbolic links")),
                            (("filter", "loop.ply", "out.ply", "--filter-nan"), ("loop.ply", "loop of symbolic")),
                            (("reconstruct", "pipe.jpg", "--preset", "tiny", "--out", "o"), ("pipe.jpg", "regular")),
                            (("reconstruct", "loop_folder", "--preset", "tiny", "--out", "o"),
                             ("loop_folder", "symbolic link that leads to nothing"))):
        done = subprocess.run([sys.executable, "-m", "yonosplat.cli", *args], capture_output=True, text=True,
                              timeout=120, cwd=tmp_path)  # a hang fails here
        one_line_error(done, *fragments)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["loop.ply", "loop_folder", "pipe.jpg", "pipe.ply"]


# =============================================================================== 7: option values


@pytest.mark.parametrize("seed", ["nan,0,0", "0,inf,0", "1,2"])
def test_a_cluster_seed_that_is_not_a_point_is_refused(tmp_path, seed):
    ply = _write(tmp_path / "scene.ply")
    done = yonosplat("filter", str(ply), str(tmp_path / "out.ply"), f"--seed-pos={seed}", "--filter-cluster", "0.5")
    one_line_error(done, "seed")
    assert not (tmp_path / "out.ply").exists()
