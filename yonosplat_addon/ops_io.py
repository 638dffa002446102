"""Import/export operators: Gaussian splat files (one pair per format of the backend's
registry, ``yonosplat.io.formats.REGISTRY``) and camera files (transforms.json, COLMAP text).

Splat files go through the backend's numpy-only ``yonosplat.io.formats`` (importing it loads
no format module and no torch) and the splat object's ``splats.build_splats`` /
``splats.splat_object_to_scene``; cameras through
``camera_files`` (which wraps ``yonosplat.io.cameras``). Every import creates its data
inside ``scene_builder.scene_transaction``, so a bad file leaves the scene unchanged.
"""

from __future__ import annotations

import os

import bpy
import numpy as np
from bpy.props import BoolProperty, EnumProperty, FloatProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper
from mathutils import Matrix

from yonosplat.io.formats import REGISTRY

from . import camera_convert, camera_files, reporting, scene_builder
from .splats import SPLAT_STYLES


def _report_error(op, what: str, path: str, exc: BaseException):
    """One report naming the path once (the backend's messages often name it already)."""
    return reporting.report_failure(op, exc, what if str(path) in reporting.error_text(exc) else f"{what} {path}")


class _ImportSplats:
    """Import a Gaussian splat file as a splat object (the format follows the file's extension)"""

    bl_options = {"REGISTER", "UNDO"}

    z_up: BoolProperty(name="Z-Up", default=False,
                       description="The file is in an OpenCV world (y down): rotate it into Blender's Z-up")
    preview_density: FloatProperty(name="Preview Density", default=0.2, min=0.001, max=1.0)
    splat_style: EnumProperty(name="Splat Style", items=SPLAT_STYLES, default="AUTO",
                              description="Blender's native splats (5.3+) or a geometry-nodes splat mesh")

    def execute(self, context):
        from yonosplat.io.formats import read_splats, stem_of

        from .splats import build_splats

        path = bpy.path.abspath(self.filepath)
        try:
            splats = read_splats(path)
        except Exception as exc:
            return _report_error(self, "cannot import", path, exc)
        name = stem_of(path)
        try:
            with scene_builder.scene_transaction(context.scene):
                obj = build_splats(name, context.collection, splats, style=self.splat_style,
                                   preview_density=self.preview_density)
                if self.z_up:
                    obj.matrix_world = Matrix(camera_convert.ZUP_FROM_OPENCV.tolist())
        except Exception as exc:
            return _report_error(self, "cannot import", path, exc)
        for other in context.selected_objects:
            other.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        self.report({"INFO"}, f"YoNoSplat: imported {splats.num_gaussians:,} Gaussians from {path}")
        return {"FINISHED"}


class _ExportSplats:
    """Export the active Gaussian splat object (the add-on's or Blender's own): what you see, with deletions and the object's transform applied"""

    @classmethod
    def poll(cls, context):
        from .splats import is_splat_object

        if not is_splat_object(context.active_object):
            cls.poll_message_set("Make a Gaussian splat object active")
            return False
        return True

    def execute(self, context):
        from yonosplat.io.formats import write_splats

        from yonosplat.io.checks import require_writable_scene

        from .splats import splat_object_to_scene

        path = bpy.path.abspath(self.filepath)
        obj = context.active_object
        try:
            splats = splat_object_to_scene(obj)
            require_writable_scene(splats, f"object {obj.name!r}")  # named by the object, before any file is made
            written = write_splats(path, splats)
        except Exception as exc:
            return _report_error(self, f"cannot export {obj.name!r} to", path, exc)
        note = f" ({written['quantised']})" if written["quantised"] else ""
        self.report({"INFO"}, f"YoNoSplat: wrote {splats.num_gaussians:,} Gaussians to {path}{note}")
        return {"FINISHED"}


def _splat_operators(entry):
    """The import and export operator classes of one registered splat format."""
    key, label = entry.operator_key, entry.label
    # An ending with a dot is a file extension; "meta.json" (a SOG folder) is a whole name.
    glob = StringProperty(default=";".join(f"*{e}" if e.startswith(".") else e for e in entry.extensions),
                          options={"HIDDEN"})
    importer = type(f"YONOSPLAT_OT_import_{key}", (_ImportSplats, bpy.types.Operator, ImportHelper), {
        "__doc__": f"Import a {label} file as a Gaussian splat object",
        "bl_idname": f"yonosplat.import_{key}", "bl_label": f"Import {label}",
        "filename_ext": entry.extension, "__annotations__": {"filter_glob": glob}})
    exporter = type(f"YONOSPLAT_OT_export_{key}", (_ExportSplats, bpy.types.Operator, ExportHelper), {
        "__doc__": f"Export the active Gaussian splat object as {label}, in world space",
        "bl_idname": f"yonosplat.export_{key}", "bl_label": f"Export {label}",
        "filename_ext": entry.extension, "__annotations__": {"filter_glob": glob}})
    return importer, exporter


SPLAT_OPERATORS = [cls for entry in REGISTRY for cls in _splat_operators(entry)]


CAMERA_FORMATS = [
    ("NERFSTUDIO", "transforms.json", "nerfstudio / instant-ngp transforms.json (OpenGL camera axes)"),
    ("COLMAP", "COLMAP text", "cameras.txt + images.txt in the chosen folder"),
]


class YONOSPLAT_OT_import_cameras(bpy.types.Operator, ImportHelper):
    """Import cameras from a transforms.json or a COLMAP text model (cameras.txt + images.txt)"""

    bl_idname = "yonosplat.import_cameras"
    bl_label = "Import Cameras"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ".json"
    filter_glob: StringProperty(default="*.json;*.txt", options={"HIDDEN"})
    z_up: BoolProperty(name="Z-Up", default=False,
                       description="The cameras are in an OpenCV world (y down): rotate them into Blender's Z-up")

    def execute(self, context):
        path = bpy.path.abspath(self.filepath)
        try:
            cameras = camera_files.read_known_cameras(path)
        except Exception as exc:
            return _report_error(self, "cannot import cameras from", path, exc)
        world = camera_convert.ZUP_FROM_OPENCV if self.z_up else np.eye(4)
        name = os.path.splitext(os.path.basename(path.rstrip(os.sep)))[0] or "cameras"
        try:
            with scene_builder.scene_transaction(context.scene):
                collection = bpy.data.collections.new(name)
                context.scene.collection.children.link(collection)
                for cam in cameras:
                    camera_files.add_camera_object(collection, cam, world)
        except Exception as exc:
            return _report_error(self, "cannot import cameras from", path, exc)
        self.report({"INFO"}, f"YoNoSplat: imported {len(cameras)} cameras into '{collection.name}'")
        return {"FINISHED"}


class YONOSPLAT_OT_export_cameras(bpy.types.Operator, ExportHelper):
    """Export the selected cameras (all scene cameras if none is selected)"""

    bl_idname = "yonosplat.export_cameras"
    bl_label = "Export Cameras"

    filename_ext = ".json"
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})
    format: EnumProperty(name="Format", items=CAMERA_FORMATS, default="NERFSTUDIO")

    def execute(self, context):
        cameras = [o for o in context.selected_objects if o.type == "CAMERA"]
        if not cameras:
            cameras = [o for o in context.scene.objects if o.type == "CAMERA"]
        if not cameras:
            self.report({"ERROR"}, "YoNoSplat: no cameras to export; add or select cameras first")
            return {"CANCELLED"}
        path = bpy.path.abspath(self.filepath)
        try:
            written = camera_files.write_cameras(path, self.format, cameras, context.scene)
        except Exception as exc:
            return _report_error(self, "cannot export cameras to", path, exc)
        self.report({"INFO"}, f"YoNoSplat: wrote {len(cameras)} cameras to {written}")
        return {"FINISHED"}


def _menu_text(entry) -> str:
    return f"Gaussian Splats, {entry.label} ({', '.join(entry.extensions)})"


def _menu_import(self, context):
    for entry in REGISTRY:
        self.layout.operator(f"yonosplat.import_{entry.operator_key}", text=_menu_text(entry))
    self.layout.operator(YONOSPLAT_OT_import_cameras.bl_idname, text="Cameras (transforms.json, COLMAP)")


def _menu_export(self, context):
    for entry in REGISTRY:
        self.layout.operator(f"yonosplat.export_{entry.operator_key}", text=_menu_text(entry))
    self.layout.operator(YONOSPLAT_OT_export_cameras.bl_idname, text="Cameras (transforms.json, COLMAP)")


classes = (*SPLAT_OPERATORS, YONOSPLAT_OT_import_cameras, YONOSPLAT_OT_export_cameras)

_register_classes, _unregister_classes = bpy.utils.register_classes_factory(classes)


def register():
    _register_classes()
    bpy.types.TOPBAR_MT_file_import.append(_menu_import)
    bpy.types.TOPBAR_MT_file_export.append(_menu_export)


def unregister():
    bpy.types.TOPBAR_MT_file_export.remove(_menu_export)
    bpy.types.TOPBAR_MT_file_import.remove(_menu_import)
    _unregister_classes()
