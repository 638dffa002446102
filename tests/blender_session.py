"""What the Blender-side session scripts share (render_session.py, addon_release_session.py,
cleanup_session.py, the session of test_addon_blender.py).

They run in one release's Python, where this folder is on sys.path as any script's own
folder is; pytest imports them too (for their constants), so nothing here imports bpy
before it is called.
"""

from __future__ import annotations

import functools
import time
from importlib import import_module
from pathlib import Path
from types import SimpleNamespace

from scenario_log import ScenarioLog

ADDON_MODULE = "bl_ext.user_default.yonosplat"  # the extension zip, installed into the user_default repository


def addon(name: str):
    """The installed add-on's module ``name`` (e.g. "splats", "jobs")."""
    return import_module(f"{ADDON_MODULE}.yonosplat_addon.{name}")


def select_only(objects) -> None:
    """Select ``objects`` and nothing else, the first one active (none when the list is empty)."""
    import bpy

    for other in bpy.context.view_layer.objects:
        other.select_set(False)
    for obj in objects:
        obj.select_set(True)
    bpy.context.view_layer.objects.active = objects[0] if objects else None


def install_zip(zip_path: str) -> list:
    """Install and enable the extension zip as a user does (Install from Disk); the operator's result."""
    import bpy

    return sorted(bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default",
                                                           enable_on_install=True))


def use_worker(worker_python: str):
    """The installed add-on's preferences, set to reconstruct through the worker backend of
    ``worker_python`` with the seeded ``tiny`` network on the CPU."""
    import bpy

    prefs = bpy.context.preferences.addons[ADDON_MODULE].preferences
    prefs.backend_mode = "SUBPROCESS"
    prefs.worker_command = f"{worker_python} -m yonosplat.worker --preset tiny --device cpu"
    return prefs


def run_installed(out: Path, install, scenarios: dict, shared) -> None:
    """Record ``install()`` as "install" in OUT/results.json; if it installed, record each of
    ``scenarios`` (name -> f(shared) -> dict) in order, given ``shared()``'s one object."""
    import bpy

    record = ScenarioLog(out / "results.json", blender=bpy.app.version_string)
    record("install")(install)
    if not record.results["install"]["ok"]:
        return
    given = shared()
    for name, run in scenarios.items():
        record(name)(functools.partial(run, given))


def register_modal_probe(parent, name: str, start, started: list):
    """Register, as ``yonosplat_test.probe_NAME``, a subclass of the registered operator class
    ``parent`` that a test drives modally (bpy has no event loop without a window): it says it
    can run modally, and its execute appends the operator to ``started`` and returns
    ``start(operator, context)``, which starts the modal run. Registering it unbinds the
    parent from its Python class ("unable to get Python class"), so run it last, and
    unregister the probe before the session ends (bpy 4.5 hangs at exit while an operator
    class is registered). Returns the probe class."""
    import bpy

    def execute(self, context):
        started.append(self)
        return start(self, context)

    probe = type(f"YONOSPLAT_TEST_OT_probe_{name}", (parent,), {
        "__doc__": f"{parent.bl_label}, driven modally by the test", "bl_idname": f"yonosplat_test.probe_{name}",
        "bl_label": f"Probe {parent.bl_label} (test)", "can_run_modal": lambda self, context: True,
        "execute": execute})
    bpy.utils.register_class(probe)
    return probe


class ModalEvent(SimpleNamespace):
    """What a window hands a modal handler (bpy makes no events without a window)."""

    def __init__(self, type: str, value: str = "NOTHING", mouse_x: int = 0, mouse_y: int = 0):
        super().__init__(type=type, value=value, mouse_x=mouse_x, mouse_y=mouse_y)


def drive_modal(operator, context, timeout: float = 300.0) -> tuple[set, int]:
    """Timer events until the handler stops running; returns its result and how many timers it took."""
    ticks, started = 0, time.monotonic()
    while time.monotonic() - started < timeout:
        result = operator.modal(context, ModalEvent("TIMER"))
        ticks += 1
        if result != {"PASS_THROUGH"}:
            return result, ticks
        time.sleep(0.05)
    raise TimeoutError("the modal handler never finished")
