"""View3D > Sidebar > YoNoSplat."""

from __future__ import annotations

import bpy

from . import backend_path, jobs, preferences, properties


class YONOSPLAT_PT_main(bpy.types.Panel):
    bl_label = "YoNoSplat"
    bl_idname = "YONOSPLAT_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "YoNoSplat"

    def draw(self, context):
        layout = self.layout
        s = properties.settings(context)
        prefs = preferences.get_preferences(context)

        if prefs.backend_mode == "IN_PROCESS":
            missing = backend_path.missing_modules()
            if missing:
                box = layout.box()
                box.label(text="Backend cannot run yet", icon="ERROR")
                box.label(text="Missing: " + ", ".join(missing))
                box.label(text="Preferences > Add-ons > YoNoSplat > Install Dependencies")

        col = layout.column(heading="Input")
        col.prop(s, "input_mode", expand=True)
        if s.input_mode == "FOLDER":
            col.prop(s, "directory", text="")
        elif s.input_mode == "FILES":
            row = col.row(align=True)
            count = len([line for line in s.file_list.splitlines() if line.strip()])
            row.label(text=f"{count} file(s) chosen")
            row.operator("yonosplat.select_images", text="", icon="FILEBROWSER")
        else:
            col.prop(s, "video_path", text="")
        col.prop(s, "views")

        col = layout.column(heading="Selected Cameras")
        col.prop(s, "use_scene_poses")
        col.prop(s, "use_scene_intrinsics")

        col = layout.column()
        col.prop(s, "model_source")
        if s.model_source == "CHECKPOINT":
            col.prop(s, "checkpoint", text="")
        elif bpy.app.online_access:
            col.operator("yonosplat.download_weights", icon="IMPORT")
        col.prop(s, "device")
        col.prop(s, "prune_threshold")
        col.prop(s, "splat_style")
        if s.splat_style != "NATIVE":
            col.prop(s, "preview_density", slider=True)
        col.prop(s, "z_up")

        running = jobs.active_job is not None and jobs.active_job.still_running()
        row = layout.row(align=True)
        row.scale_y = 1.4
        if running:
            row.operator("yonosplat.cancel", icon="CANCEL")
            layout.progress(factor=s.progress, type="BAR", text=f"{s.stage} {s.progress * 100:.0f}%")
        else:
            row.operator_context = "INVOKE_DEFAULT"
            row.operator("yonosplat.reconstruct", icon="PLAY")
        row = layout.row(align=True)
        row.operator("yonosplat.camera_path", icon="CAMERA_DATA")
        row.operator("yonosplat.render_settings", text="Render Settings", icon="SCENE")
        if s.last_summary:
            box = layout.box()
            for line in _wrap(s.last_summary, 40):
                box.label(text=line)


def _wrap(text: str, width: int) -> list[str]:
    lines, line = [], ""
    for word in text.split():
        if line and len(line) + len(word) + 1 > width:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}".strip()
    return lines + ([line] if line else [])


class YONOSPLAT_PT_cleanup(bpy.types.Panel):
    """Clean-up tools for the active splat object (ops_cleanup.py); each opens its settings in the redo panel."""

    bl_label = "Clean Up"
    bl_idname = "YONOSPLAT_PT_cleanup"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "YoNoSplat"
    bl_parent_id = "YONOSPLAT_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        col = self.layout.column(align=True)
        col.operator("yonosplat.remove_by_opacity", icon="GHOST_ENABLED")
        col.operator("yonosplat.remove_by_size", icon="FULLSCREEN_ENTER")
        col.operator("yonosplat.remove_outside", icon="CUBE")
        col.operator("yonosplat.remove_floaters", icon="PARTICLES")
        col.operator("yonosplat.keep_largest_cluster", icon="STICKY_UVS_LOC")
        col.operator("yonosplat.decimate", icon="MOD_DECIM")
        col.operator("yonosplat.reduce_sh", icon="SHADING_RENDERED")
        col.separator()
        col.operator("yonosplat.apply_splat_transform", icon="OBJECT_ORIGIN")


classes = (YONOSPLAT_PT_main, YONOSPLAT_PT_cleanup)

register, unregister = bpy.utils.register_classes_factory(classes)
