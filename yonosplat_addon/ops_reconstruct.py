"""yonosplat.reconstruct and yonosplat.cancel.

With a UI (invoke) the run is modal (jobs.JobOperator): the backend works on a thread,
a timer polls it, progress shows in the status bar and the panel, and Esc or the Cancel
button stops it. Called from a script or in background mode (execute) it runs to the
end on the calling thread; errors are reported as ERROR (reporting.py), which makes
``bpy.ops.yonosplat.reconstruct(...)`` raise RuntimeError. Blender data is only created
after the backend succeeded, inside a transaction, so failures change nothing.
"""

from __future__ import annotations

import os

import bpy
from bpy.props import BoolProperty, CollectionProperty, EnumProperty, FloatProperty, IntProperty, StringProperty
from yonosplat.errors import Cancelled, InputError

from . import jobs, preferences, properties, reporting, runner, scene_builder, scene_cameras
from .splats import SPLAT_STYLES


class YONOSPLAT_OT_reconstruct(jobs.JobOperator, bpy.types.Operator):
    """Reconstruct 3D Gaussians from the input images (or video) and add them with their cameras"""

    bl_idname = "yonosplat.reconstruct"
    bl_label = "Reconstruct"
    bl_options = {"REGISTER", "UNDO"}

    # Inputs: any of these; when none is set, the panel's input is used.
    directory: StringProperty(name="Folder", subtype="DIR_PATH", options={"SKIP_SAVE"})
    files: CollectionProperty(type=bpy.types.OperatorFileListElement, options={"HIDDEN", "SKIP_SAVE"})
    filepaths: StringProperty(
        name="File Paths", description="Input image paths, one per line (for scripts)", options={"SKIP_SAVE"}
    )
    video: StringProperty(name="Video", subtype="FILE_PATH", options={"SKIP_SAVE"})

    # Options: when not given, the panel's value (scene.yonosplat) is used.
    views: IntProperty(name="Views", min=0, default=0)
    use_scene_poses: BoolProperty(name="Known Poses")
    use_scene_intrinsics: BoolProperty(name="Known Intrinsics")
    checkpoint: StringProperty(name="Checkpoint", subtype="FILE_PATH", description="Empty: the default model")
    device: EnumProperty(name="Device", items=properties.DEVICES, default="auto")
    prune_threshold: FloatProperty(name="Prune Below", min=0.0, max=1.0, default=0.005, precision=4)
    preview_density: FloatProperty(name="Preview Density", min=0.001, max=1.0, default=0.2)
    z_up: BoolProperty(name="Z-Up", default=True)
    splat_style: EnumProperty(name="Splat Style", items=SPLAT_STYLES, default="AUTO")
    model_preset: StringProperty(name="Model Preset", options={"HIDDEN", "SKIP_SAVE"})

    redraw_areas = ("VIEW_3D",)  # the sidebar panel shows the progress
    _name = ""

    # ------------------------------------------------------------------ options
    def _option(self, context, name: str):
        if self.properties.is_property_set(name):
            return getattr(self, name)
        return getattr(properties.settings(context), name)

    def _inputs(self, context) -> list[str]:
        if len(self.files) and any(f.name for f in self.files):
            folder = bpy.path.abspath(self.directory)
            return [os.path.join(folder, f.name) for f in self.files if f.name]
        if self.filepaths.strip():
            return [bpy.path.abspath(line.strip()) for line in self.filepaths.splitlines() if line.strip()]
        if self.video:
            return [bpy.path.abspath(self.video)]
        if self.directory:
            return [bpy.path.abspath(self.directory)]
        s = properties.settings(context)
        if s.input_mode == "FOLDER" and s.directory:
            return [bpy.path.abspath(s.directory)]
        if s.input_mode == "FILES" and s.file_list.strip():
            return [bpy.path.abspath(line.strip()) for line in s.file_list.splitlines() if line.strip()]
        if s.input_mode == "VIDEO" and s.video_path:
            return [bpy.path.abspath(s.video_path)]
        raise InputError(f"no input: choose a {s.input_mode.lower()} in the YoNoSplat panel, "
                         "or pass directory, files, filepaths or video")

    def _checkpoint(self, context) -> str | None:
        if self.properties.is_property_set("checkpoint"):
            return bpy.path.abspath(self.checkpoint) if self.checkpoint else None
        s = properties.settings(context)
        if s.model_source == "CHECKPOINT":
            if not s.checkpoint:
                raise InputError("model is set to 'Checkpoint' but no checkpoint path is given; choose one or use Default")
            return bpy.path.abspath(s.checkpoint)
        return None

    def _request(self, context) -> runner.ReconstructionRequest:
        prefs = preferences.get_preferences(context)
        use_poses = self._option(context, "use_scene_poses")
        use_intrinsics = self._option(context, "use_scene_intrinsics")
        known = []
        if use_poses or use_intrinsics:
            known = scene_cameras.snapshot_cameras(context.selected_objects)
            if not known:
                raise InputError("'Known Poses/Intrinsics' is on but no camera is selected; "
                                 "select one camera per image or turn the option off")
        views = self._option(context, "views")
        inputs = self._inputs(context)
        self._name = scene_builder.collection_name_for(inputs)
        return runner.ReconstructionRequest(
            inputs=inputs,
            views=views or None,
            known_cameras=known,
            use_known_poses=use_poses,
            use_known_intrinsics=use_intrinsics,
            checkpoint=self._checkpoint(context),
            preset=(self.model_preset or prefs.model_preset or None),
            device=self._option(context, "device"),
            prune_threshold=self._option(context, "prune_threshold"),
            backend_mode=prefs.backend_mode,
            worker_command=prefs.worker_command,
        )

    # ------------------------------------------------------------------ running
    def execute(self, context):
        return self._run(context, wait=True)

    def invoke(self, context, event):
        return self._run(context, wait=False)

    def _run(self, context, wait: bool) -> set:
        s = properties.settings(context)
        try:
            job = jobs.ReconstructionJob(self._request(context))
            s.running, s.progress, s.stage = True, 0.0, "starting"
            return self.run_job(context, job, wait)
        except Exception as exc:  # the run did not start: bad settings, or another run is going on
            s.running = False
            return reporting.report_failure(self, exc)

    def job_progress(self, context, job):
        s = properties.settings(context)
        s.stage, s.progress = job.stage_text, job.fraction

    def job_finished(self, context, job: jobs.ReconstructionJob):
        s = properties.settings(context)
        s.running = False
        s.stage = ""
        if job.error is not None:
            level, message = reporting.failure(job.error)
            if isinstance(job.error, Cancelled):
                s.last_summary = "Cancelled; nothing was changed"
                message = "reconstruction cancelled; nothing was changed"
            else:
                s.last_summary = f"Failed: {message}"[:500]
            self.report({level}, f"YoNoSplat: {message}")
            return {"CANCELLED"}
        outcome = job.outcome
        try:
            collection = scene_builder.build_result(
                context.scene, outcome, self._name,
                z_up=self._option(context, "z_up"),
                preview_density=self._option(context, "preview_density"),
                poses_from_scene=job.request.use_known_poses,
                splat_style=self._option(context, "splat_style"),
            )
        except Exception as exc:
            level, message = reporting.failure(exc)
            s.last_summary = f"Failed: {message}"[:500]
            self.report({level}, f"YoNoSplat: could not build the result: {message}")
            return {"CANCELLED"}
        recon = outcome.reconstruction
        s.progress = 1.0
        untrained = recon.info.get("model_trained") is False
        s.last_summary = (
            f"{recon.num_gaussians:,} Gaussians from {recon.num_views} views in {job.elapsed:.1f} s "
            f"-> collection '{collection.name}'; model: {recon.info.get('model', 'unknown')}"
            + (" - UNTRAINED, the result is meaningless: download the official weights or choose a checkpoint"
               if untrained else "")
        )
        self.report({"WARNING" if untrained else "INFO"}, f"YoNoSplat: {s.last_summary}")
        return {"FINISHED"}


class YONOSPLAT_OT_cancel(bpy.types.Operator):
    """Stop the running reconstruction; nothing is added to the scene"""

    bl_idname = "yonosplat.cancel"
    bl_label = "Cancel"

    def execute(self, context):
        if not jobs.cancel_active():
            self.report({"WARNING"}, "YoNoSplat: no reconstruction is running")
            return {"CANCELLED"}
        self.report({"INFO"}, "YoNoSplat: cancelling...")
        return {"FINISHED"}


class YONOSPLAT_OT_select_images(bpy.types.Operator):
    """Choose input image files for the panel"""

    bl_idname = "yonosplat.select_images"
    bl_label = "Choose Images"

    directory: StringProperty(subtype="DIR_PATH", options={"SKIP_SAVE"})
    files: CollectionProperty(type=bpy.types.OperatorFileListElement, options={"HIDDEN", "SKIP_SAVE"})
    filter_image: BoolProperty(default=True, options={"HIDDEN", "SKIP_SAVE"})
    filter_folder: BoolProperty(default=True, options={"HIDDEN", "SKIP_SAVE"})

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        paths = [os.path.join(self.directory, f.name) for f in self.files if f.name]
        if not paths:
            self.report({"ERROR"}, "YoNoSplat: no image files were chosen")
            return {"CANCELLED"}
        s = properties.settings(context)
        s.file_list = "\n".join(paths)
        s.input_mode = "FILES"
        return {"FINISHED"}


classes = (YONOSPLAT_OT_reconstruct, YONOSPLAT_OT_cancel, YONOSPLAT_OT_select_images)

register, unregister = bpy.utils.register_classes_factory(classes)
