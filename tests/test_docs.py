"""The docs' rules, checked on the tree.

- Source comments hold no measurements: timings and speed-ups belong in benchmarks/results/
  and the docs that quote them (issue 27). Comments and docstrings of the Python sources
  of the backend, the add-on, the data generator and tools/ are searched for a number with a
  unit of time ("took 3.2 s", "1.9 -> 0.76 s", "50 ms") or a measured speed-up ("16x faster",
  "10 % slower"). A setting is named by its constant instead ("PROGRESS_MIN_INTERVAL").
- The README's first screen says what the project is, how to install it in Blender and that
  real photos need the official weights; its two set-up commands exist and CI runs one.
- benchmarks/README.md's table links one results file per row, and each exists.
- The Markdown files of the front door link only files that exist.
"""

from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SOURCE_ROOTS = ["backend", "yonosplat_addon", "datagen", "tools", "__init__.py"]
SKIPPED_PARTS = {"__pycache__", ".venv", "build", "site-packages"}

_NUMBER = r"(?<![\w.])\d+(?:[.,]\d+)?"
TIMING = re.compile(
    _NUMBER + r"\s*(?:(?:-|to|->)\s*\d+(?:[.,]\d+)?\s*)?"
    r"(?:s|ms|µs|us|ns|sec|secs|seconds?|min|mins|minutes?|h|hr|hrs|hours?)(?![\w²³])"
    r"|" + _NUMBER + r"\s*(?:x|×|times|%|-fold)\s+(?:faster|slower|quicker|the speed)"
    r"|(?:faster|slower|speed-?up)\s+(?:by|of)\s+(?:about\s+)?" + _NUMBER,
    re.IGNORECASE)


def comment_lines(source: str):
    """(line number, text) of every comment and every module, class and function docstring."""
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT:
            yield token.start[0], token.string
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            docstring = node.body[0] if node.body else None
            if (isinstance(docstring, ast.Expr) and isinstance(docstring.value, ast.Constant)
                    and isinstance(docstring.value.value, str)):
                for offset, line in enumerate(docstring.value.value.splitlines()):
                    yield docstring.lineno + offset, line


def timing_claims(path: Path) -> list[str]:
    return [f"{path.relative_to(REPO) if path.is_relative_to(REPO) else path}:{line}: {text.strip()}"
            for line, text in comment_lines(path.read_text(encoding="utf-8")) if TIMING.search(text)]


def python_sources() -> list[Path]:
    files = []
    for root in SOURCE_ROOTS:
        path = REPO / root
        if path.is_file():
            files.append(path)
        elif path.is_dir():
            files += [f for f in sorted(path.rglob("*.py")) if not SKIPPED_PARTS & set(f.relative_to(REPO).parts)]
    return files


def test_the_search_covers_the_sources():
    names = {str(f.relative_to(REPO)) for f in python_sources()}
    for expected in ["backend/yonosplat/model/quantize.py", "backend/yonosplat/data/procedural.py",
                     "yonosplat_addon/demo.py", "tools/build_extension.py"]:
        assert expected in names, f"{expected} is not searched for timing comments"
    if (REPO / "datagen").is_dir():
        assert any(name.startswith("datagen/") for name in names)


@pytest.mark.parametrize("text", [
    "# took 3.2 s on two cores", "# 1.9 -> 0.76 s for the body", "# about 50 ms per stage",
    "# 16x faster than torch", "# runs about 10 % faster than float64", "# 0.3-0.4 s a step",
    "# a speed-up of 2.5 over the loop", "# within 2 minutes", '"""Compiles in about 26 s."""'])
def test_a_planted_timing_comment_is_found(tmp_path, text):
    planted = tmp_path / "planted.py"
    planted.write_text(f"{text}\n\ndef f():\n    return 1\n" if text.startswith("#")
                       else f"def f():\n    {text}\n    return 1\n")
    assert timing_claims(planted), f"the search misses {text!r}"


@pytest.mark.parametrize("text", [
    "# float32 counts are exact", "# seconds between progress frames (PROGRESS_MIN_INTERVAL)",
    "# SH degree 3, 256 entries, 24-bit fixed point", "# x0s, x1s of each camera", "# 4x the width",
    "# several small trees build faster than one big one"])
def test_comments_without_measurements_pass(tmp_path, text):
    planted = tmp_path / "plain.py"
    planted.write_text(f"{text}\nlabel = 'took 3.2 s'  # a string, not a comment\n")
    assert timing_claims(planted) == []


def test_source_comments_hold_no_timings():
    found = [claim for path in python_sources() for claim in timing_claims(path)]
    assert not found, ("timings in source comments (move them to benchmarks/results/ and the docs):\n"
                       + "\n".join(found))


# -- the README's first screen ------------------------------------------------------------

FIRST_SCREEN_LINES = 30


def test_the_readme_first_screen_says_what_how_and_which_weights():
    first = "\n".join((REPO / "README.md").read_text(encoding="utf-8").splitlines()[:FIRST_SCREEN_LINES])
    for needed, why in [("Gaussian splat", "what it is"), ("docs/images/demo.png", "the picture"),
                        ("bash tools/setup.sh", "the set-up command"), ("bash tools/test.sh", "the test command"),
                        ("tools/build_extension.py", "how to build the zip"), ("Install from Disk", "how to install it"),
                        ("download-weights", "that real photos need the official weights"),
                        ("CC BY-NC 4.0", "the weights' licence")]:
        assert needed in first, f"README.md's first {FIRST_SCREEN_LINES} lines lack {why} ({needed!r})"


def test_the_set_up_commands_are_the_ones_ci_runs():
    assert (REPO / "tools/setup.sh").is_file() and (REPO / "tools/test.sh").is_file()
    assert "bash tools/test.sh" in (REPO / ".ci/run").read_text(encoding="utf-8")


# -- links ------------------------------------------------------------------------------

LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
FRONT_DOOR = ["README.md", "CHANGELOG.md", "benchmarks/README.md", "docs/performance.md", "docs/formats.md"]


def relative_links(markdown: Path) -> list[str]:
    return [target for target in LINK.findall(markdown.read_text(encoding="utf-8"))
            if not re.match(r"[a-z]+:", target) and not target.startswith("#")]


def test_each_benchmark_row_links_an_existing_results_file():
    rows = [line for line in (REPO / "benchmarks/README.md").read_text(encoding="utf-8").splitlines()
            if line.startswith("|") and not line.startswith("|---") and not line.startswith("| What")]
    assert len(rows) >= 10
    for row in rows:
        targets = [t for t in LINK.findall(row) if t.startswith("results/")]
        assert targets, f"benchmarks/README.md: a row without its results file: {row[:80]}"
        for target in targets:
            assert (REPO / "benchmarks" / target.split("#")[0]).is_file(), f"benchmarks/README.md links {target}"


@pytest.mark.parametrize("name", FRONT_DOOR)
def test_front_door_links_exist(name):
    markdown = REPO / name
    missing = [t for t in relative_links(markdown) if not (markdown.parent / t.split("#")[0]).exists()]
    assert not missing, f"{name} links files that do not exist: {missing}"
