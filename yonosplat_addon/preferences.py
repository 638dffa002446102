"""Add-on preferences: where the backend runs, and the buttons that set it up.

- backend_mode / worker_command: run in Blender's Python or in a worker process.
- Install Dependencies: pip into the extension's user folder (only with online access).
- Test Connection: reports device, torch version and model of the chosen backend.
- Download Official Weights: the backend's downloader (only with online access).
"""

from __future__ import annotations

import threading
from types import SimpleNamespace

import bpy
from bpy.props import BoolProperty, EnumProperty, StringProperty

from . import backend_path, deps_install, jobs

BACKEND_MODES = [
    ("IN_PROCESS", "In Blender", "Run the backend inside Blender's Python (needs PyTorch there)"),
    ("SUBPROCESS", "Worker Process", "Run the backend in a separate Python started by the worker command"),
]

OFFLINE_REASON = (
    "Online access is disabled: enable Preferences > System > Network > Allow Online Access "
    "(or start Blender with --online-mode) to let the add-on download"
)


class YONOSPLAT_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = backend_path.ADDON_PACKAGE

    backend_mode: EnumProperty(name="Backend", items=BACKEND_MODES, default="IN_PROCESS")
    worker_command: StringProperty(
        name="Worker Command",
        description="Command that starts a worker, split like a shell would but run without one, "
        "e.g. '/path/to/python -m yonosplat.worker'",
        default="",
    )
    model_preset: StringProperty(
        name="Model Preset",
        description="Developer option: a built-in untrained network such as 'tiny' instead of a checkpoint",
        default="",
    )

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "backend_mode")
        if self.backend_mode == "SUBPROCESS":
            layout.prop(self, "worker_command")
        else:
            missing = backend_path.missing_requirements()
            box = layout.box()
            if missing:
                box.label(text="Missing in Blender's Python: " + ", ".join(missing), icon="ERROR")
            else:
                box.label(text="All backend dependencies found", icon="CHECKMARK")
            row = box.row()
            row.enabled = bpy.app.online_access
            row.operator(YONOSPLAT_OT_install_dependencies.bl_idname, icon="IMPORT")
            if not bpy.app.online_access:
                box.label(text=OFFLINE_REASON, icon="INFO")
            if _install_job is not None:
                box.label(text=f"pip: {_install_job.status}")
        row = layout.row()
        row.operator_context = "INVOKE_DEFAULT"
        row.operator(YONOSPLAT_OT_test_connection.bl_idname, icon="PLUGIN")
        if connection_status:
            layout.label(text=connection_status)
        layout.prop(self, "model_preset")


def get_preferences(context=None):
    """The add-on preferences, or the defaults when the add-on is not registered (e.g. demo)."""
    context = context or bpy.context
    addon = context.preferences.addons.get(backend_path.ADDON_PACKAGE)
    if addon is not None and addon.preferences is not None:
        return addon.preferences
    return SimpleNamespace(backend_mode="IN_PROCESS", worker_command="", model_preset="")


_install_job: deps_install.PipInstall | None = None


class YONOSPLAT_OT_install_dependencies(bpy.types.Operator):
    """Install PyTorch (CPU) and the backend's other dependencies into this add-on's folder"""

    bl_idname = "yonosplat.install_dependencies"
    bl_label = "Install Dependencies"

    _timer = None

    @classmethod
    def poll(cls, context):
        if not bpy.app.online_access:
            cls.poll_message_set(OFFLINE_REASON)
            return False
        return _install_job is None or _install_job.done.is_set()

    def execute(self, context):
        global _install_job
        if not bpy.app.online_access:  # poll is skipped by some callers: check again
            self.report({"ERROR"}, OFFLINE_REASON)
            return {"CANCELLED"}
        target = backend_path.user_site_packages(create=True)
        if target is None:
            self.report({"ERROR"}, "the add-on is not installed as an extension; install it first")
            return {"CANCELLED"}
        _install_job = deps_install.PipInstall(deps_install.pip_command(target)).start()
        if bpy.app.background:
            _install_job.done.wait()
            return self._finish(context)
        self._timer = context.window_manager.event_timer_add(0.5, window=context.window)
        context.window_manager.progress_begin(0, 1)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "ESC":
            _install_job.cancel()
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        context.workspace.status_text_set(f"YoNoSplat pip: {_install_job.status}")
        for area in context.screen.areas if context.screen else ():
            area.tag_redraw()
        if not _install_job.done.is_set():
            return {"PASS_THROUGH"}
        context.window_manager.event_timer_remove(self._timer)
        context.window_manager.progress_end()
        context.workspace.status_text_set(None)
        return self._finish(context)

    def _finish(self, context):
        backend_path.ensure_backend_importable()
        if _install_job.returncode == 0:
            self.report({"INFO"}, _install_job.outcome())
            return {"FINISHED"}
        self.report({"ERROR"}, _install_job.outcome())
        return {"CANCELLED"}


connection_job: jobs.ConnectionJob | None = None
connection_status = ""  # the last test's outcome, shown in the preferences


def _connection_text(job: jobs.ConnectionJob) -> tuple[str, str]:
    """(report level, message) of a finished connection test."""
    from yonosplat.errors import Cancelled

    if isinstance(job.error, Cancelled):
        return "WARNING", "connection test cancelled"
    if job.error is not None:
        return "ERROR", f"backend not reachable: {job.error}"
    return "INFO", "backend OK - " + ", ".join(f"{key}: {value}" for key, value in job.outcome.items())


def poll_connection_job():
    """bpy.app.timers callback: seconds until the next look while the test runs, None when done."""
    global connection_status
    job = connection_job
    if job is None:
        return None
    if not job.poll():
        connection_status = f"testing... ({job.elapsed:.0f} s)"
        return 0.2
    level, connection_status = _connection_text(job)
    print(f"YoNoSplat: {connection_status}")
    return None


class YONOSPLAT_OT_test_connection(bpy.types.Operator):
    """Start (or reach) the backend with the current settings and report its device, torch version and model; runs in the background (Esc cancels)"""

    bl_idname = "yonosplat.test_connection"
    bl_label = "Test Connection"

    wait: BoolProperty(name="Wait", default=False, options={"SKIP_SAVE"},
                       description="Wait for the answer (scripts); otherwise the test runs in the background")

    _timer = None

    def _start(self, context) -> jobs.ConnectionJob:
        global connection_job, connection_status
        if connection_job is not None and not connection_job.poll():
            connection_job.cancel()  # a new test replaces one still waiting
        prefs = get_preferences(context)
        scene_settings = getattr(context.scene, "yonosplat", None)
        checkpoint, device = None, "auto"
        if scene_settings is not None:
            device = scene_settings.device
            if scene_settings.model_source == "CHECKPOINT":
                checkpoint = bpy.path.abspath(scene_settings.checkpoint) or None
        connection_job = jobs.ConnectionJob(prefs.backend_mode, prefs.worker_command, checkpoint,
                                            prefs.model_preset or None, device)
        connection_status = "testing..."
        return connection_job

    def _finish(self, job) -> set:
        global connection_status
        level, connection_status = _connection_text(job)
        self.report({level}, f"YoNoSplat: {connection_status}")
        return {"FINISHED"} if level == "INFO" else {"CANCELLED"}

    def execute(self, context):
        job = self._start(context)
        if self.wait:
            try:
                job.run_sync()
            except Exception:  # kept in job.error and reported by _finish
                pass
            return self._finish(job)
        job.start()
        bpy.app.timers.register(poll_connection_job, first_interval=0.2)
        self.report({"INFO"}, "YoNoSplat: testing the connection in the background; the answer appears in the "
                              "add-on's preferences and the system console")
        return {"FINISHED"}

    def invoke(self, context, event):
        if self.wait or context.window is None:
            return self.execute(context)
        self._start(context).start()
        self._timer = context.window_manager.event_timer_add(0.2, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        job = connection_job
        if event.type == "ESC":
            job.cancel()
        if event.type != "TIMER" and event.type != "ESC":
            return {"PASS_THROUGH"}
        context.workspace.status_text_set(f"YoNoSplat: testing the connection ({job.elapsed:.0f} s, Esc cancels)")
        if not job.poll():
            return {"RUNNING_MODAL"} if event.type == "ESC" else {"PASS_THROUGH"}
        context.window_manager.event_timer_remove(self._timer)
        context.workspace.status_text_set(None)
        return self._finish(job)


class YONOSPLAT_OT_download_weights(bpy.types.Operator):
    """Download the official YoNoSplat weights (CC BY-NC 4.0: non-commercial use only) with the backend's downloader"""

    bl_idname = "yonosplat.download_weights"
    bl_label = "Download Official Weights"

    model: EnumProperty(name="Model", items=[
        ("re10k", "RealEstate10K", "Trained on RealEstate10K (indoor and outdoor walkthroughs)"),
        ("dl3dv", "DL3DV", "Trained on DL3DV (varied scenes)"),
    ], default="re10k")

    _timer = None
    _thread = None
    _state: dict = {}

    @classmethod
    def poll(cls, context):
        if not bpy.app.online_access:
            cls.poll_message_set(OFFLINE_REASON)
            return False
        return True

    def execute(self, context):
        if not bpy.app.online_access:
            self.report({"ERROR"}, OFFLINE_REASON)
            return {"CANCELLED"}
        backend_path.ensure_backend_importable()
        try:
            from yonosplat.weights import download_official
        except ImportError as exc:
            self.report({"ERROR"}, f"this backend has no weight downloader ({exc}); use 'yonosplat download-weights'")
            return {"CANCELLED"}
        self._state = {"stage": "starting", "path": None, "error": None}

        def work():
            try:
                self._state["path"] = download_official(
                    self.model, progress=lambda stage, fraction: self._state.update(stage=stage))
            except Exception as exc:  # reported on the main thread
                self._state["error"] = exc

        self._thread = threading.Thread(target=work, name="yonosplat-download", daemon=True)
        self._thread.start()
        if bpy.app.background or context.window is None:
            self._thread.join()
            return self._finish()
        self._timer = context.window_manager.event_timer_add(0.5, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        context.workspace.status_text_set(f"YoNoSplat: {self._state['stage']}")
        if self._thread.is_alive():
            return {"PASS_THROUGH"}
        context.window_manager.event_timer_remove(self._timer)
        context.workspace.status_text_set(None)
        return self._finish()

    def _finish(self):
        if self._state["error"] is not None:
            self.report({"ERROR"}, f"download failed: {self._state['error']}")
            return {"CANCELLED"}
        self.report({"INFO"}, f"official weights saved to {self._state['path']}; the Default model now uses them")
        return {"FINISHED"}


classes = (
    YONOSPLAT_AP_preferences,
    YONOSPLAT_OT_install_dependencies,
    YONOSPLAT_OT_test_connection,
    YONOSPLAT_OT_download_weights,
)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    if connection_job is not None:
        connection_job.cancel()
    if bpy.app.timers.is_registered(poll_connection_job):
        bpy.app.timers.unregister(poll_connection_job)
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
