"""The YoNoSplat Blender add-on: panel, operators, preferences and the batch command.

Registration imports no torch and touches no network: the backend is found (bundled
``backend/`` or an installed ``yonosplat``) but only imported in full when a
reconstruction runs. The splat object itself lives in ``splats/``.

Importing this package needs no bpy; the bpy modules load in ``register()``, so pure
helpers such as ``camera_convert`` stay usable anywhere.
"""

from __future__ import annotations

from . import backend_path

backend_path.ensure_backend_importable()

_cli_handle = None


def _modules():
    from . import ops_camera_path, ops_cleanup, ops_io, ops_reconstruct, ops_render, panel, preferences, properties

    return (properties, preferences, ops_reconstruct, ops_io, ops_cleanup, ops_camera_path, ops_render, panel)


def register():
    global _cli_handle
    from . import cli_command

    backend_path.ensure_backend_importable()
    for module in _modules():
        module.register()
    _cli_handle = cli_command.register()


def unregister():
    global _cli_handle
    from . import cli_command, jobs, redo_cache, runner

    jobs.cancel_all()  # a reconstruction, pip, a connection test: each is asked to stop
    runner.close_workers()
    redo_cache.clear()  # the kept result holds the last reconstruction's arrays
    cli_command.unregister(_cli_handle)
    _cli_handle = None
    for module in reversed(_modules()):
        module.unregister()
