"""Shared helpers for the exporters."""


class ExportError(Exception):
    """The scene cannot be rendered; the message is meant for the user."""


class Warnings(list):
    """Messages for the user, as (severity, text); errors do not stop the render
    (the rest of the scene is still rendered) but are reported as errors. One per
    export, so it also carries the export's temporary VDB files ({volume: (name, path)})."""

    def __init__(self, *args):
        super().__init__(*args)
        self.temp_vdbs = {}

    def add(self, msg, severity="WARNING"):
        if (severity, msg) not in self:
            self.append((severity, msg))

    def error(self, msg):
        self.add(msg, "ERROR")


def matrix_rows(m):
    """A mathutils.Matrix as nested tuples of rows (what the core expects)."""
    return tuple(tuple(float(v) for v in row) for row in m)


def rgb(value):
    return tuple(float(v) for v in tuple(value)[:3])
