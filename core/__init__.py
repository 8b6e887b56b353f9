"""ReebRig's core: the paper's pipeline in pure Python (numpy, scipy, networkx, trimesh, scikit-image).

Nothing under ``core`` imports ``bpy``; modules import each other relatively so the package
works both as ``core`` (tests, ``batch.py``) and inside the installed extension.
"""

__version__ = "0.1.0"
