"""ReebRig: kinematic structure of captured motion as an animated, bound armature.

A Blender extension (Blender 4.2+ manifest) around the pure-Python ``core`` package, which
implements Mukasa et al., *Finding Kinematic Structure in Time Series Volume Data*. This module
imports ``bpy`` only inside :func:`register` and :func:`unregister`, so ``core`` and ``batch.py``
work without Blender.
"""

_registered = []


def register():
    """Register the property groups, operators, menus and sidebar panels."""
    from . import operators, panels

    for module in (panels, operators):
        module.register()
        _registered.append(module)


def unregister():
    """Unregister everything :func:`register` registered, in reverse order."""
    while _registered:
        _registered.pop().unregister()
