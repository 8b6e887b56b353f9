"""Operator: Extract Kinematic Structure (the whole pipeline, then the armature and binding).

In the interface the operator is modal: a timer steps ``core.pipeline.iter_pipeline`` so the
window redraws, the progress bar and status text follow each stage and frame, and Esc cancels.
``execute()`` (background mode, scripts) drains the same generator. The scene is changed only
once the pipeline has finished, so an error or a cancel leaves it as it was.
"""

import re

import bpy

from ..core import pipeline
from ..core.errors import InputError, ReebRigError


def pipeline_options(context):
    """PipelineOptions from the scene's ReebRig settings (the sidebar)."""
    s = context.scene.reebrig
    source, up, scale = s.source, s.up, s.scale
    if s.collection is not None and s.kind == "meshes":
        from .sequence import capture_from_scene, folder_source
        folder = folder_source(s.collection)
        if folder is not None:
            # The pipeline reads the files itself (lazily, in its worker processes).
            source, up, scale = folder
        else:
            frames = (s.frame_start, s.frame_end) if s.use_frame_range else None
            source = capture_from_scene(context, s.collection, frames=frames)
            up, scale = "Z", 1.0
    elif not source:
        raise InputError("Source: choose a mesh-sequence folder, an .abc file or a "
                         "multi-view folder (ReebRig tab > Capture)")
    return pipeline.PipelineOptions(
        source=source, kind=s.kind,
        frames=(s.frame_start, s.frame_end) if s.use_frame_range else None,
        topology=s.topology, ends=s.ends or None, up=up, scale=scale,
        fps=context.scene.render.fps / context.scene.render.fps_base,
        jobs=s.jobs or None, cache=bpy.path.abspath(s.cache) if s.cache else None,
        rest_frame=s.rest_frame if s.rest_frame >= 0 else None,
        max_vertices=s.max_vertices, max_total_vertices=s.max_total_vertices,
        max_voxels=s.max_voxels, max_graph=s.max_graph)


def apply_output(context, output):
    """Create the armature (and bound mesh) of a finished run; undo it all on failure."""
    from .writers import scene_from_output
    kinds = ("objects", "armatures", "meshes", "actions", "texts")
    before = {kind: set(getattr(bpy.data, kind)) for kind in kinds}
    scene = context.scene
    keep = (scene.frame_start, scene.frame_end, scene.render.fps, scene.render.fps_base)
    s = scene.reebrig
    try:
        objects = scene_from_output(output, fps=scene.render.fps / scene.render.fps_base,
                                    context=context, bind=s.bind_mesh)
    except BaseException:
        for kind in kinds:  # objects first, then the data they used
            collection = getattr(bpy.data, kind)
            for item in set(collection) - before[kind]:
                collection.remove(item)
        (scene.frame_start, scene.frame_end, scene.render.fps, scene.render.fps_base) = keep
        raise
    s.armature = objects["armature"]
    return objects


#: The batch options that core's messages name, as the sidebar calls them.
UI_NAMES = {
    "--topology auto": "Topology 'Auto'", "--topology": "Topology", "--ends": "End Points",
    "--frames": "Frame Range", "--cache": "Cache", "--rest-frame": "Rest Frame",
    "--max-vertices": "Size Guards > Vertices per Frame",
    "--max-total-vertices": "Size Guards > Frames x Vertices",
    "--max-voxels": "Size Guards > Hull Voxels", "--max-graph": "Size Guards > Reeb Regions",
    "--scale": "Scale", "--up": "Up Axis", "--meshes": "Source", "--multiview": "Source"}


def ui_message(text: str) -> str:
    """A core message with the batch options it names replaced by the sidebar's names."""
    for option in sorted(UI_NAMES, key=len, reverse=True):
        text = re.sub(re.escape(option) + r"\b(?!-)", UI_NAMES[option], text)
    return text


def report_error(operator, exc):
    """One line in the interface, never a traceback; ``{'CANCELLED'}`` (no undo step)."""
    if isinstance(exc, ReebRigError):
        operator.report({"ERROR"}, ui_message(str(exc)))
    else:  # a bug: one line too; the traceback on the console only with REEBRIG_DEBUG
        import os
        import traceback
        if os.environ.get("REEBRIG_DEBUG"):
            traceback.print_exc()
        operator.report({"ERROR"}, f"ReebRig internal error: {type(exc).__name__}: {exc}")
    return {"CANCELLED"}


def report_done(operator, objects, result):
    """The finished run's one-line report; the operator's ``{'FINISHED'}``."""
    operator.report({"INFO"}, f"{objects['armature'].name}: {result.n_joints} joints on "
                    f"{result.n_frames} frames")
    return {"FINISHED"}


class REEBRIG_OT_extract(bpy.types.Operator):
    """Find the kinematic structure of the capture and create an animated, bound armature"""

    bl_idname = "reebrig.extract"
    bl_label = "Extract Kinematic Structure"
    bl_options = {"REGISTER", "UNDO"}

    _timer = None
    _generator = None

    @classmethod
    def poll(cls, context):
        return getattr(context.scene, "reebrig", None) is not None

    def execute(self, context):
        try:
            output = pipeline.run_pipeline(pipeline_options(context))
            objects = apply_output(context, output)
        except Exception as exc:
            return report_error(self, exc)
        return report_done(self, objects, output.result)

    def invoke(self, context, event):
        if context.window is None or bpy.app.background:
            return self.execute(context)
        try:
            self._generator = pipeline.iter_pipeline(pipeline_options(context))
        except Exception as exc:
            return report_error(self, exc)
        wm = context.window_manager
        wm.progress_begin(0, 1000)
        self._timer = wm.event_timer_add(0.01, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "ESC":
            self._finish(context)
            self.report({"WARNING"}, "Extract cancelled: the scene is unchanged")
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        try:
            progress = next(self._generator)
        except StopIteration as stop:
            self._finish(context)
            try:
                objects = apply_output(context, stop.value)
            except Exception as exc:
                return report_error(self, exc)
            return report_done(self, objects, stop.value.result)
        except Exception as exc:
            self._finish(context)
            return report_error(self, exc)
        context.window_manager.progress_update(int(1000 * progress.fraction))
        context.workspace.status_text_set(
            f"ReebRig {100 * progress.fraction:.0f}% - {progress.stage}: {progress.message} "
            "(Esc to cancel)")
        return {"RUNNING_MODAL"}

    def _finish(self, context):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        if self._generator is not None:
            self._generator.close()
            self._generator = None
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)


CLASSES = (REEBRIG_OT_extract,)
