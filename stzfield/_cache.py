"""Where numba's on-disk cache of stzfield's kernels lives.

numba invalidates a cached function only when its own source file changes, not when a
function it calls (in another module) does: after an edit of ``laws.py`` the cached
``layer.layer_rhs`` would still run the old laws. The kernels are therefore cached in a
directory named by a hash of all kernel sources (under $STZFIELD_CACHE_DIR, default
~/.cache/stzfield), so any change to any kernel gives a fresh cache.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

def kernel_modules() -> list[Path]:
    """Every module of the package that compiles cached kernels (it calls ``begin()``)."""
    here = Path(__file__).parent
    return sorted(p for p in here.rglob("*.py") if "_cache.begin()" in p.read_text(encoding="utf-8")
                  and p.name != "_cache.py")


def kernel_cache_dir() -> Path:
    digest = hashlib.sha256()
    for path in kernel_modules():
        digest.update(path.read_bytes())
    base = Path(os.environ.get("STZFIELD_CACHE_DIR", Path.home() / ".cache" / "stzfield"))
    return base / f"numba-{digest.hexdigest()[:16]}"


_depth = 0
_saved = None


def begin():
    """Called at the top of each kernel module (before its first ``@njit(cache=True)``):
    numba's cache directory is read when a function is decorated. Nested kernel imports
    count, so the directory is restored only after the outermost one."""
    global _depth, _saved
    import numba

    if _depth == 0:
        _saved = numba.config.CACHE_DIR
        path = kernel_cache_dir()
        try:
            path.mkdir(parents=True, exist_ok=True)
            numba.config.CACHE_DIR = str(path)
        except OSError:  # unwritable home: numba's default locations
            pass
    _depth += 1


def end():
    """Called at the bottom of each kernel module."""
    global _depth
    import numba

    _depth -= 1
    if _depth == 0:
        numba.config.CACHE_DIR = _saved
