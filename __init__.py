"""YoNoSplat for Blender: the extension's entry point.

Blender imports this file as the extension package (``bl_ext.<repository>.yonosplat``
when installed); everything lives in the ``yonosplat_addon`` sub-package, imported
relatively so the add-on works under any package name.
"""

from . import yonosplat_addon


def register():
    yonosplat_addon.register()


def unregister():
    yonosplat_addon.unregister()
