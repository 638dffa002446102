"""Add-on preferences: where the backend runs, and the buttons that set it up.

- backend_mode / worker_command: run in Blender's Python or in a worker process.
- Install Dependencies: pip into the extension's user folder (only with online access).
- Test Connection: reports device, torch version and model of the chosen backend.
- Download Official Weights: the backend's downloader (only with online access).

The three buttons run their work as jobs.BackgroundJob through jobs.JobOperator: in the
background with progress in the status bar (Esc cancels pip and the connection test),
or to the end with ``wait=True`` from scripts.
"""

from __future__ import annotations

from types import SimpleNamespace

import bpy
from bpy.props import BoolProperty, EnumProperty, StringProperty

from . import backend_path, deps_install, jobs, reporting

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
                box.label(text=f"pip: {_install_status(_install_job)}")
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


def _install_status(job: deps_install.PipInstall) -> str:
    """What the preferences show under the button: pip's current step, or how it ended."""
    if not job.poll():
        return job.stage_text
    return job.outcome if job.error is None else reporting.error_text(job.error)


class YONOSPLAT_OT_install_dependencies(jobs.JobOperator, bpy.types.Operator):
    """Install PyTorch (CPU) and the backend's other dependencies into this add-on's folder"""

    bl_idname = "yonosplat.install_dependencies"
    bl_label = "Install Dependencies"

    wait: BoolProperty(name="Wait", default=False, options={"SKIP_SAVE"},
                       description="Wait until pip is done (scripts); otherwise it runs in the background")

    redraw_areas = ("PREFERENCES",)  # the preferences show pip's progress

    @classmethod
    def poll(cls, context):
        if not bpy.app.online_access:
            cls.poll_message_set(OFFLINE_REASON)
            return False
        return _install_job is None or _install_job.poll()

    def execute(self, context):
        global _install_job
        if not bpy.app.online_access:  # poll is skipped by some callers: check again
            self.report({"ERROR"}, OFFLINE_REASON)
            return {"CANCELLED"}
        target = backend_path.user_site_packages(create=True)
        if target is None:
            self.report({"ERROR"}, "YoNoSplat: the add-on is not installed as an extension; install it first")
            return {"CANCELLED"}
        _install_job = deps_install.PipInstall(deps_install.pip_command(target))
        return self.run_job(context, _install_job, self.wait)

    def job_finished(self, context, job):
        backend_path.ensure_backend_importable()
        if job.error is not None:
            return reporting.report_failure(self, job.error)
        self.report({"INFO"}, f"YoNoSplat: {job.outcome}")
        return {"FINISHED"}


connection_job: jobs.ConnectionJob | None = None
connection_status = ""  # the last test's outcome, shown in the preferences


def _connection_text(job: jobs.ConnectionJob) -> tuple[str, str]:
    """(report level, message) of a finished connection test."""
    from yonosplat.errors import Cancelled

    if isinstance(job.error, Cancelled):
        return "WARNING", "connection test cancelled"
    if job.error is not None:
        level, message = reporting.failure(job.error)
        return level, f"backend not reachable: {message}"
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


class YONOSPLAT_OT_test_connection(jobs.JobOperator, bpy.types.Operator):
    """Start (or reach) the backend with the current settings and report its device, torch version and model; runs in the background (Esc cancels)"""

    bl_idname = "yonosplat.test_connection"
    bl_label = "Test Connection"

    wait: BoolProperty(name="Wait", default=False, options={"SKIP_SAVE"},
                       description="Wait for the answer (scripts); otherwise the test runs in the background")

    redraw_areas = ("PREFERENCES",)  # the preferences show the answer

    def _new_job(self, context) -> jobs.ConnectionJob:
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

    def job_finished(self, context, job) -> set:
        global connection_status
        level, connection_status = _connection_text(job)
        self.report({level}, f"YoNoSplat: {connection_status}")
        return {"FINISHED"} if level == "INFO" else {"CANCELLED"}

    def execute(self, context):
        job = self._new_job(context)
        if self.wait:
            return self.run_job(context, job, wait=True)
        # From a script with a UI: return at once and let a timer pick up the answer.
        job.start()
        bpy.app.timers.register(poll_connection_job, first_interval=0.2)
        self.report({"INFO"}, "YoNoSplat: testing the connection in the background; the answer appears in the "
                              "add-on's preferences and the system console")
        return {"FINISHED"}

    def invoke(self, context, event):
        if self.wait or context.window is None:
            return self.execute(context)
        return self.run_job(context, self._new_job(context))


class YONOSPLAT_OT_download_weights(jobs.JobOperator, bpy.types.Operator):
    """Download the official YoNoSplat weights (CC BY-NC 4.0: non-commercial use only) with the backend's downloader"""

    bl_idname = "yonosplat.download_weights"
    bl_label = "Download Official Weights"

    model: EnumProperty(name="Model", items=[
        ("re10k", "RealEstate10K", "Trained on RealEstate10K (indoor and outdoor walkthroughs)"),
        ("dl3dv", "DL3DV", "Trained on DL3DV (varied scenes)"),
    ], default="re10k")
    wait: BoolProperty(name="Wait", default=False, options={"SKIP_SAVE"},
                       description="Wait until the download is done (scripts); otherwise it runs in the background")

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
        return self.run_job(context, jobs.DownloadJob(self.model), self.wait)

    def job_finished(self, context, job) -> set:
        if job.error is not None:
            return reporting.report_failure(self, job.error, "download failed")
        self.report({"INFO"}, f"YoNoSplat: official weights saved to {job.outcome}; the Default model now uses them")
        return {"FINISHED"}


classes = (
    YONOSPLAT_AP_preferences,
    YONOSPLAT_OT_install_dependencies,
    YONOSPLAT_OT_test_connection,
    YONOSPLAT_OT_download_weights,
)

_register_classes, _unregister_classes = bpy.utils.register_classes_factory(classes)


def register():
    _register_classes()


def unregister():
    # A connection test may still run: stop it and the timer that waits for it.
    if connection_job is not None:
        connection_job.cancel()
    if bpy.app.timers.is_registered(poll_connection_job):
        bpy.app.timers.unregister(poll_connection_job)
    _unregister_classes()
