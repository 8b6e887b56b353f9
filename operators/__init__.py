"""Operators of the ReebRig extension: thin classes over ``core`` and the scene adapters.

Each module of ``MODULES`` exposes ``CLASSES`` and optionally ``MENUS`` ((menu class name,
draw function) pairs); ``register`` collects them.
"""

from importlib import import_module

MODULES = ("op_import", "op_demo", "op_extract", "op_bind", "op_export", "op_structure",
           "op_rigify", "import_multiview", "render_silhouettes", "blender_cameras", "op_report")

_classes = []
_menus = []


def _modules():
    for name in MODULES:
        yield import_module(f"{__name__}.{name}")


def register():
    import bpy
    for module in _modules():
        for cls in getattr(module, "CLASSES", ()):
            bpy.utils.register_class(cls)
            _classes.append(cls)
        for menu_name, draw in getattr(module, "MENUS", ()):
            getattr(bpy.types, menu_name).append(draw)
            _menus.append((menu_name, draw))


def unregister():
    import bpy
    while _menus:
        menu_name, draw = _menus.pop()
        getattr(bpy.types, menu_name).remove(draw)
    while _classes:
        bpy.utils.unregister_class(_classes.pop())
