"""Install the backend's dependencies into the extension's own folder with pip (no bpy here).

pip runs in a subprocess of Blender's Python (``sys.executable``), never through a
shell, with ``--target`` pointing at the extension's user ``site-packages``. torch
comes from PyTorch's CPU wheel index so a multi-GB CUDA build is never pulled by
accident. Blender's own numpy is pinned so the target never holds a second,
incompatible numpy. The caller checks ``bpy.app.online_access`` first. ``PipInstall`` is a
``jobs.BackgroundJob``, so the preferences button runs it like every other background operator.
"""

from __future__ import annotations

import re
import subprocess
import sys

from yonosplat.errors import Cancelled

from .backend_path import RUNTIME_REQUIREMENTS
from .jobs import BackgroundJob
from .runner import SetupError

TORCH_CPU_INDEX = "https://download.pytorch.org/whl/cpu"
REQUIREMENTS = [*RUNTIME_REQUIREMENTS.values(), "huggingface_hub"]  # huggingface_hub: Download Official Weights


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

INSTALLED = "dependencies installed; restart Blender if PyTorch is still reported missing"


class PipInstall(BackgroundJob):
    """pip on a background thread: its steps are the job's progress, its output is kept in ``lines``.

    The outcome is the one-line INSTALLED message; a failing pip raises SetupError (with its
    exit code and last line of output); a cancel stops pip and raises Cancelled."""

    thread_name = "yonosplat-pip"

    def __init__(self, argv: list[str], bootstrap_pip: bool = True):
        super().__init__()
        self.argv = argv
        self.bootstrap_pip = bootstrap_pip
        self.lines: list[str] = []
        self._process: subprocess.Popen | None = None

    def compute(self, progress, cancel):
        try:
            if self.bootstrap_pip:
                progress("checking pip", 0.0)
                ensure_pip(self.argv[0])
            self._process = subprocess.Popen(
                self.argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1
            )
        except (OSError, subprocess.CalledProcessError) as exc:
            raise SetupError(f"could not start pip: {exc}") from None
        if cancel.is_set():  # cancelled while pip was starting
            self._process.terminate()
        for line in self._process.stdout:
            line = line.rstrip()
            self.lines.append(line)
            match = _STEP.match(line)
            if match:
                progress(f"{match.group(1)} {match.group(2)}"[:120], 0.0)
        returncode = self._process.wait()
        if cancel.is_set():
            raise Cancelled("installing the dependencies was cancelled; some packages may be installed already")
        if returncode != 0:
            tail = next((line for line in reversed(self.lines) if line.strip()), "no output")
            raise SetupError(f"pip failed (exit code {returncode}): {tail}")
        return INSTALLED

    def cancel(self) -> None:
        super().cancel()
        if self._process is not None and self._process.poll() is None:
            self._process.terminate()


def ensure_pip(python: str | None = None) -> None:
    """Blender's Python may ship without pip: bootstrap it with ensurepip (offline)."""
    python = python or sys.executable
    if subprocess.run([python, "-m", "pip", "--version"], capture_output=True).returncode != 0:
        subprocess.run([python, "-m", "ensurepip", "--user"], check=True, capture_output=True)
