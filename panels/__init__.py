"""Sidebar of the ReebRig extension: the scene settings and the "ReebRig" viewport tab."""

from . import properties

_classes = []


def register():
    import bpy
    from . import sidebar
    properties.register()
    for cls in sidebar.CLASSES:
        bpy.utils.register_class(cls)
        _classes.append(cls)


def unregister():
    import bpy
    while _classes:
        bpy.utils.unregister_class(_classes.pop())
    properties.unregister()
