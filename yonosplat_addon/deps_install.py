"""Install the backend's dependencies into the extension's own folder with pip (no bpy here).

pip runs in a subprocess of Blender's Python (``sys.executable``), never through a
shell, with ``--target`` pointing at the extension's user ``site-packages``. torch
comes from PyTorch's CPU wheel index so a multi-GB CUDA build is never pulled by
accident. Blender's own numpy is pinned so the target never holds a second,
incompatible numpy. The caller checks ``bpy.app.online_access`` first.
"""

from __future__ import annotations

import re
import subprocess
import sys
import threading
from typing import Callable

TORCH_CPU_INDEX = "https://download.pytorch.org/whl/cpu"
REQUIREMENTS = [
    "torch==2.13.0",
    "safetensors",
    "tqdm",
    "opencv-python-headless<4.12",
    "pillow",
    "scikit-image",
    "huggingface_hub",  # for Download Official Weights
]


def pip_command(target: str, requirements: list[str] | None = None, python: str | None = None) -> list[str]:
    """The argv that installs ``requirements`` into ``target``."""
    import numpy

    reqs = list(requirements or REQUIREMENTS) + [f"numpy=={numpy.__version__}"]
    return [
        python or sys.executable, "-m", "pip", "install", "--disable-pip-version-check",
        "--no-input", "--upgrade", "--target", target,
        "--extra-index-url", TORCH_CPU_INDEX, *reqs,
    ]


_STEP = re.compile(r"^(Collecting|Downloading|Installing collected packages|Successfully installed)\s*(.*)")


class PipInstall:
    """pip on a background thread; ``lines`` and ``status`` are read by the UI's timer."""

    def __init__(self, argv: list[str], bootstrap_pip: bool = True):
        self.argv = argv
        self.bootstrap_pip = bootstrap_pip
        self.lines: list[str] = []
        self.status = "starting"
        self.returncode: int | None = None
        self.done = threading.Event()
        self._process: subprocess.Popen | None = None

    def start(self) -> "PipInstall":
        threading.Thread(target=self._run, name="yonosplat-pip", daemon=True).start()
        return self

    def _run(self) -> None:
        try:
            if self.bootstrap_pip:
                self.status = "checking pip"
                ensure_pip(self.argv[0])
            self._process = subprocess.Popen(
                self.argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1
            )
            for line in self._process.stdout:
                line = line.rstrip()
                self.lines.append(line)
                match = _STEP.match(line)
                if match:
                    self.status = f"{match.group(1)} {match.group(2)}"[:120]
            self.returncode = self._process.wait()
        except (OSError, subprocess.CalledProcessError) as exc:
            self.lines.append(f"could not start pip: {exc}")
            self.returncode = -1
        self.status = "finished" if self.returncode == 0 else f"failed (exit code {self.returncode})"
        self.done.set()

    def cancel(self) -> None:
        if self._process is not None and self._process.poll() is None:
            self._process.terminate()

    def outcome(self) -> str:
        """A one-line result for the user."""
        if self.returncode == 0:
            return "dependencies installed; restart Blender if PyTorch is still reported missing"
        tail = next((line for line in reversed(self.lines) if line.strip()), "no output")
        return f"pip failed (exit code {self.returncode}): {tail}"


def ensure_pip(python: str | None = None) -> None:
    """Blender's Python may ship without pip: bootstrap it with ensurepip (offline)."""
    python = python or sys.executable
    if subprocess.run([python, "-m", "pip", "--version"], capture_output=True).returncode != 0:
        subprocess.run([python, "-m", "ensurepip", "--user"], check=True, capture_output=True)


def run_blocking(argv: list[str], on_line: Callable[[str], None] | None = None) -> int:
    """Run pip to completion (background mode); returns its exit code."""
    job = PipInstall(argv).start()
    seen = 0
    while not job.done.wait(0.2):
        if on_line:
            for line in job.lines[seen:]:
                on_line(line)
            seen = len(job.lines)
    if on_line:
        for line in job.lines[seen:]:
            on_line(line)
    return job.returncode
