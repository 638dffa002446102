"""yonosplat.reconstruct and yonosplat.cancel.

With a UI (invoke) the run is modal (jobs.JobOperator): the backend works on a thread,
a timer polls it, progress shows in the status bar and the panel, and Esc (over the 3D
view that started it) or the Cancel button stops it. Called from a script or in
background mode (execute) it runs to the end on the calling thread; errors are
reported as ERROR (reporting.py), which makes ``bpy.ops.yonosplat.reconstruct(...)``
raise RuntimeError. Blender data is only created after the backend succeeded, inside a
transaction, so failures change nothing.

Redo (*Adjust Last Operation*) offers only the options that change how the result is
built; the network's result is kept (redo_cache.py), so a redo rebuilds the scene from
it and never runs the network on the main thread.
"""

from __future__ import annotations

import dataclasses
import os

import bpy
from bpy.props import BoolProperty, CollectionProperty, EnumProperty, FloatProperty, IntProperty, StringProperty
from yonosplat.errors import Cancelled, InputError

from . import jobs, preferences, properties, redo_cache, reporting, runner, scene_builder, scene_cameras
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

    # Options: when not given, the panel's value (scene.yonosplat) is used. A run records the
    # values it used here, so that a redo repeats them; SKIP_SAVE keeps them from becoming
    # the next run's values in place of the panel's.
    views: IntProperty(name="Views", min=0, default=0, options={"SKIP_SAVE"})
    use_scene_poses: BoolProperty(name="Known Poses", options={"SKIP_SAVE"})
    use_scene_intrinsics: BoolProperty(name="Known Intrinsics", options={"SKIP_SAVE"})
    checkpoint: StringProperty(name="Checkpoint", subtype="FILE_PATH", description="Empty: the default model",
                               options={"SKIP_SAVE"})
    device: EnumProperty(name="Device", items=properties.DEVICES, default="auto", options={"SKIP_SAVE"})
    prune_threshold: FloatProperty(name="Prune Below", min=0.0, max=1.0, default=0.005, precision=4,
                                   options={"SKIP_SAVE"})
    preview_density: FloatProperty(name="Preview Density", min=0.001, max=1.0, default=0.2, options={"SKIP_SAVE"})
    z_up: BoolProperty(name="Z-Up", default=True, options={"SKIP_SAVE"})
    splat_style: EnumProperty(name="Splat Style", items=SPLAT_STYLES, default="AUTO", options={"SKIP_SAVE"})
    model_preset: StringProperty(name="Model Preset", options={"HIDDEN", "SKIP_SAVE"})
    # Set by a run once its result is built: the kept result (redo_cache.py) a redo rebuilds.
    kept_result: StringProperty(name="Kept Result", options={"HIDDEN", "SKIP_SAVE"})

    # What the redo panel may change: how the kept result is built, never the network's inputs.
    REBUILD_OPTIONS = ("splat_style", "preview_density", "z_up", "prune_threshold")

    redraw_areas = ("VIEW_3D",)  # the sidebar panel shows the progress
    _name = ""
    _request_made: runner.ReconstructionRequest | None = None  # what the running job was asked, before pruning

    # ------------------------------------------------------------------ options
    def _option(self, context, name: str):
        """The operator's value when set, else the panel's; recorded on the operator for a redo."""
        if self.properties.is_property_set(name):
            return getattr(self, name)
        value = getattr(properties.settings(context), name)
        setattr(self, name, value)
        return value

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
        path = None
        if s.model_source == "CHECKPOINT":
            if not s.checkpoint:
                raise InputError("model is set to 'Checkpoint' but no checkpoint path is given; choose one or use Default")
            path = bpy.path.abspath(s.checkpoint)
        self.checkpoint = path or ""
        return path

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
        if not self.properties.is_property_set("filepaths") and not len(self.files):
            self.filepaths = "\n".join(inputs)  # a redo reads the same inputs, whatever the panel says then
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
    def draw(self, context):
        """The redo panel: only what rebuilds from the kept result (see redo_cache.py)."""
        layout = self.layout
        layout.use_property_split = True
        for name in self.REBUILD_OPTIONS:
            layout.prop(self, name)
        layout.label(text="Inputs and model: change them in the sidebar and run again", icon="INFO")

    def execute(self, context):
        return self._run(context, wait=True)

    def invoke(self, context, event):
        return self._run(context, wait=False)

    def _run(self, context, wait: bool) -> set:
        s = properties.settings(context)
        try:
            if self.kept_result:  # a redo: rebuild the kept result; never the network on this thread
                return self._rebuild(context)
            request = self._request(context)
            kept = redo_cache.recall(request)
            if kept is not None:  # the same run again: rebuild, no network
                self.kept_result = kept[0]
                return self._build(context, kept[1], elapsed=None)
            # The network's result is kept unpruned, so a redo can prune it differently.
            job = jobs.ReconstructionJob(dataclasses.replace(request, prune_threshold=0.0))
            self._request_made = request
            s.running, s.progress, s.stage = True, 0.0, "starting"
            return self.run_job(context, job, wait)
        except Exception as exc:  # the run did not start: bad settings, or another run is going on
            s.running = False
            return reporting.report_failure(self, exc)

    def _rebuild(self, context) -> set:
        outcome = redo_cache.kept(self.kept_result)
        if outcome is None:
            raise InputError("the result to adjust is no longer kept (another reconstruction ran since, or the "
                             "add-on was reloaded); run Reconstruct again")
        self._name = scene_builder.collection_name_for(self._inputs(context))
        return self._build(context, outcome, elapsed=None)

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
        result = self._build(context, job.outcome, elapsed=job.elapsed)
        if result == {"FINISHED"}:  # kept only once built: a redo adjusts what the scene shows
            self.kept_result = redo_cache.remember(self._request_made, job.outcome)
        return result

    def _build(self, context, outcome: runner.ReconstructionOutcome, elapsed: float | None) -> set:
        """Prune the network's result, build it into the scene and report; ``elapsed`` None: from the kept result."""
        s = properties.settings(context)
        outcome = _pruned(outcome, self._option(context, "prune_threshold"))
        try:
            collection = scene_builder.build_result(
                context.scene, outcome, self._name,
                z_up=self._option(context, "z_up"),
                preview_density=self._option(context, "preview_density"),
                poses_from_scene=self._option(context, "use_scene_poses"),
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
        took = "rebuilt from the last run" if elapsed is None else f"in {elapsed:.1f} s"
        s.last_summary = (
            f"{recon.num_gaussians:,} Gaussians from {recon.num_views} views {took} "
            f"-> collection '{collection.name}'; model: {recon.info.get('model', 'unknown')}"
            + (" - UNTRAINED, the result is meaningless: download the official weights or choose a checkpoint"
               if untrained else "")
        )
        self.report({"WARNING" if untrained else "INFO"}, f"YoNoSplat: {s.last_summary}")
        return {"FINISHED"}


def _pruned(outcome: runner.ReconstructionOutcome, threshold: float) -> runner.ReconstructionOutcome:
    """The outcome without the Gaussians below ``threshold`` opacity (the backend's own rule)."""
    recon = outcome.reconstruction.subset(outcome.reconstruction.scene.opacities >= threshold)  # a copy: the kept result stays
    recon.info = {**recon.info, "prune_threshold": threshold, "gaussians": recon.num_gaussians,
                  "gaussians_before_pruning": outcome.reconstruction.num_gaussians}
    return dataclasses.replace(outcome, reconstruction=recon)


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
