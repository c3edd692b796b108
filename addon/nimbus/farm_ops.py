"""Render on the farm from Blender: submit the saved .blend to a Ray cluster.

The farm driver (`python -m nimbus.farm`) runs as a subprocess of the Python named in the
add-on's preferences (a Nimbus checkout's .venv has Ray): Ray is never imported into
Blender's own Python, which ships its own TBB. The job's progress shows in the status bar
and the render panel, and each merged frame is loaded into an Image as it is written."""
import os
import queue
import re
import subprocess
import threading
from pathlib import Path

import bpy
from bpy.props import IntProperty, StringProperty

PROGRESS = re.compile(r"farm: \[[# ]*\] (\d+)/(\d+) ranges(.*)")
WROTE = re.compile(r"frame (-?\d+): wrote (.+?) \(")


def default_python():
    """The Nimbus checkout's .venv Python, when the add-on runs from a checkout."""
    p = Path(__file__).resolve().parents[2] / ".venv" / "bin" / "python"
    return str(p) if p.is_file() else ""


class FarmJob:
    """One driver subprocess and what it said: progress (done, total), the frames written,
    the summary line and the error, read on a thread so Blender never blocks."""

    def __init__(self, argv, env=None):
        self.argv = argv
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                                     bufsize=1)
        self.lines = queue.Queue()
        self.done, self.total, self.text = 0, 0, "Farm: starting"
        self.frames, self.errors, self.summary = [], [], None
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\r\n"))
        self.proc.stdout.close()
        self.lines.put(None)

    def poll(self):
        """Take what the driver printed since the last call. Returns (new frames [(frame,
        path)], finished)."""
        new, finished = [], False
        while True:
            try:
                line = self.lines.get_nowait()
            except queue.Empty:
                break
            if line is None:
                finished = True
                self.proc.wait()
                break
            for piece in line.split("\r"):  # the bar redraws itself with carriage returns
                m = PROGRESS.search(piece)
                if m:
                    self.done, self.total = int(m.group(1)), int(m.group(2))
                    self.text = f"Farm: {self.done}/{self.total} ranges{m.group(3)}"
                m = WROTE.match(piece)
                if m:
                    new.append((int(m.group(1)), m.group(2)))
                if piece.startswith("nimbus: error:"):
                    self.errors.append(piece[len("nimbus: error:"):].strip())
                if piece.startswith("nimbus: engine="):
                    self.summary = piece
        self.frames += new
        return new, finished

    @property
    def returncode(self):
        return self.proc.returncode

    def cancel(self):
        """Ctrl-C for the driver: it stops and keeps the finished ranges (a later submit resumes)."""
        if self.proc.poll() is None:
            self.proc.send_signal(2)


JOB = None  # the job in flight (one at a time)


def _addon_prefs(context):
    addon = context.preferences.addons.get(__package__)
    return addon.preferences if addon is not None else None


class NimbusFarmPreferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    farm_python: StringProperty(name="Farm Python", subtype="FILE_PATH", default=default_python(),
                                description="A Python with Ray and Nimbus (a Nimbus checkout's .venv/bin/python) "
                                "that runs the farm driver")

    def draw(self, context):
        self.layout.prop(self, "farm_python")


def farm_command(context, python, animation):
    """The driver's command line for the open, saved .blend."""
    scene = context.scene
    ns = scene.nimbus
    out = bpy.path.abspath(ns.farm_output)
    argv = [python, "-m", "nimbus.farm", bpy.data.filepath, "--spp", str(ns.samples), "--chunks",
            str(ns.farm_chunks), "--out", out]
    if animation:
        argv += ["--frames", f"{scene.frame_start}-{scene.frame_end}"]
    if ns.farm_address.strip():
        argv += ["--address", ns.farm_address.strip()]
    return argv


def why_not(context, python):
    """Why the scene cannot go to the farm now, or None."""
    if not bpy.data.is_saved:
        return "save the .blend first: the farm renders the saved file"
    if bpy.data.is_dirty and not bpy.app.background:  # (background Blender reads every file as dirty)
        return "the .blend has unsaved changes: save it first (the farm renders the saved file)"
    if context.scene.nimbus.time_limit > 0:
        return "farm renders use a fixed sample count: a time limit cannot be merged across ranges; set Time Limit to 0"
    if context.scene.nimbus.use_adaptive_sampling:
        return ("adaptive sampling cannot be merged exactly across ranges: turn Noise Threshold off for farm "
                "renders")
    if not python or not os.path.isfile(python):
        return f"the Farm Python '{python}' does not exist: set it in the Nimbus add-on's preferences"
    if JOB is not None and JOB.returncode is None:
        return "a farm job is already running"
    return None


def _poll_job():
    """A timer: the job's progress into the status bar and panel, its frames into Images."""
    global JOB
    job = JOB
    if job is None:
        return None
    new, finished = job.poll()
    for frame, path in new:
        name = f"Nimbus Farm {frame}"
        img = bpy.data.images.get(name)
        if img is None:
            img = bpy.data.images.load(path)
            img.name = name
        else:
            img.filepath = path
            img.reload()
    wm = bpy.context.window_manager
    wm.nimbus_farm_status = job.text if not finished else (
        f"Farm: done ({len(job.frames)} frames)" if job.returncode == 0 else
        f"Farm: failed: {'; '.join(job.errors) or 'exit ' + str(job.returncode)}")
    for win in wm.windows:
        for area in win.screen.areas:
            area.tag_redraw()
    try:
        bpy.context.workspace.status_text_set(None if finished else job.text)
    except AttributeError:  # (no workspace in this context, as in background Blender)
        pass
    return None if finished else 0.5


class NIMBUS_OT_farm_render(bpy.types.Operator):
    bl_idname = "nimbus.farm_render"
    bl_label = "Render on Farm"
    bl_description = "Render the saved .blend on a Ray cluster with Nimbus' farm (frames and sample ranges)"

    animation: bpy.props.BoolProperty(name="Animation", default=False,
                                      description="Render the scene's frame range, not just the current frame")

    def execute(self, context):
        global JOB
        prefs = _addon_prefs(context)
        python = prefs.farm_python if prefs is not None else default_python()
        why = why_not(context, python)
        if why:
            self.report({"ERROR"}, f"Nimbus farm: {why}")
            return {"CANCELLED"}
        env = dict(os.environ)
        env.pop("PYTHONHOME", None)  # Blender's own, not the farm Python's
        JOB = FarmJob(farm_command(context, python, self.animation), env=env)
        context.window_manager.nimbus_farm_status = JOB.text
        if not bpy.app.background:
            bpy.app.timers.register(_poll_job, first_interval=0.5)
        self.report({"INFO"}, "Nimbus farm: job submitted")
        return {"FINISHED"}


class NIMBUS_OT_farm_cancel(bpy.types.Operator):
    bl_idname = "nimbus.farm_cancel"
    bl_label = "Cancel Farm Job"
    bl_description = "Stop the farm job (finished ranges are kept; submitting again resumes)"

    def execute(self, context):
        if JOB is None or JOB.returncode is not None:
            self.report({"WARNING"}, "Nimbus farm: no job is running")
            return {"CANCELLED"}
        JOB.cancel()
        return {"FINISHED"}


def draw_farm(layout, context):
    ns = context.scene.nimbus
    col = layout.column()
    col.prop(ns, "farm_address")
    col.prop(ns, "farm_chunks")
    col.prop(ns, "farm_output")
    row = col.row(align=True)
    row.operator(NIMBUS_OT_farm_render.bl_idname, text="Render Frame on Farm").animation = False
    row.operator(NIMBUS_OT_farm_render.bl_idname, text="Render Animation on Farm").animation = True
    if JOB is not None and JOB.returncode is None:
        col.operator(NIMBUS_OT_farm_cancel.bl_idname)
    status = context.window_manager.nimbus_farm_status
    if status:
        col.label(text=status)


CLASSES = (NimbusFarmPreferences, NIMBUS_OT_farm_render, NIMBUS_OT_farm_cancel)


def register():
    for c in CLASSES:
        bpy.utils.register_class(c)
    bpy.types.WindowManager.nimbus_farm_status = StringProperty(name="Farm Status", default="")


def unregister():
    global JOB
    if JOB is not None:
        JOB.cancel()
        JOB = None
    del bpy.types.WindowManager.nimbus_farm_status
    for c in reversed(CLASSES):
        bpy.utils.unregister_class(c)
