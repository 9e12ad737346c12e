"""stzfield: STZ model of sheared, vibrated fault gouge resolved across the layer.

The names below load on first use (PEP 562), so that ``stzfield --help`` starts at once
and a Ctrl-C during start-up reaches the command line's handler.
"""

from ._version import __version__  # noqa: F401
from .errors import OutputError, RunInterrupted, SceneError, SolverError, SweepError

_LAZY = {"Scene": "scene", "load_scene": "scene", "make_scene": "scene", "build_model": "runner",
         "run": "runner", "read_output": "output", "file_info": "output"}

__all__ = ["Scene", "SceneError", "OutputError", "SolverError", "SweepError", "RunInterrupted",
           "load_scene", "make_scene", "build_model", "run", "read_output", "file_info"]


MODULES = ("accuracy", "diagnostics", "fit", "lab", "output", "paper", "plots", "records",
           "runner", "scene", "stability", "sweep")  # stzfield.sweep.sweep(...) without an import


def __getattr__(name):
    import importlib

    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    if name in MODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'stzfield' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY) | set(MODULES))
