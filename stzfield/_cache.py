"""Where numba's on-disk cache of stzfield's kernels lives.

numba invalidates a cached function only when its own source file changes, not when a
function it calls (in another module) does: after an edit of ``laws.py`` the cached
``layer.layer_rhs`` would still run the old laws. The kernels are therefore cached in a
directory named by a hash of all kernel sources (under $STZFIELD_CACHE_DIR, default
~/.cache/stzfield), so any change to any kernel gives a fresh cache.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from pathlib import Path

KERNEL_MODULES = ("laws.py", "layer.py", "linalg.py", "rodas.py")


def kernel_cache_dir() -> Path:
    here = Path(__file__).parent
    digest = hashlib.sha256()
    for name in KERNEL_MODULES:
        digest.update((here / name).read_bytes())
    base = Path(os.environ.get("STZFIELD_CACHE_DIR", Path.home() / ".cache" / "stzfield"))
    return base / f"numba-{digest.hexdigest()[:16]}"


@contextlib.contextmanager
def kernel_cache():
    """Point numba's cache at ``kernel_cache_dir()`` while the kernels are decorated."""
    import numba

    old = numba.config.CACHE_DIR
    path = kernel_cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
        numba.config.CACHE_DIR = str(path)
    except OSError:  # unwritable home: fall back to numba's default locations
        pass
    try:
        yield path
    finally:
        numba.config.CACHE_DIR = old
