"""stzfield: STZ model of sheared, vibrated fault gouge resolved across the layer."""


__version__ = "0.1.0"

from ._cache import kernel_cache  # noqa: E402

with kernel_cache():
    from . import laws, layer, linalg, rodas  # noqa: E402, F401  (compiled kernels, cached on disk)

from .scene import Scene, SceneError, load_scene, make_scene  # noqa: E402
from .run import build_model, run  # noqa: E402
from .output import read_output  # noqa: E402

__all__ = ["Scene", "SceneError", "load_scene", "make_scene", "build_model", "run", "read_output"]
