"""stzfield: STZ model of sheared, vibrated fault gouge resolved across the layer."""


from ._version import __version__  # noqa: F401

from ._cache import kernel_cache  # noqa: E402

with kernel_cache():
    from . import laws, layer, linalg, rodas  # noqa: E402, F401  (compiled kernels, cached on disk)

from .errors import OutputError, RunInterrupted, SceneError, SolverError, SweepError  # noqa: E402
from .scene import Scene, load_scene, make_scene  # noqa: E402
from .run import build_model, run  # noqa: E402
from .output import file_info, read_output  # noqa: E402

__all__ = ["Scene", "SceneError", "OutputError", "SolverError", "SweepError", "RunInterrupted",
           "load_scene", "make_scene", "build_model", "run", "read_output", "file_info"]
