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
import sys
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
FAST_BLAS_PROBE = False


def load_cython_blas_alone():
    """Load scipy's ``scipy.linalg.cython_blas`` extension from its own file, without running
    ``scipy/linalg/__init__.py``.

    numba probes for a BLAS the first time it compiles or loads a cached kernel, by importing
    that module, and Python then imports the whole of scipy.linalg first (about 0.2 s, most
    of it scipy's array-API layer), which a run of the command line never uses: stzfield's
    kernels call no BLAS. Done, by ``begin`` before the first kernel module is compiled or
    loaded, only where ``FAST_BLAS_PROBE`` is set: by the command line for its own process
    (``cli.console``), where nothing reads the attribute ``scipy.linalg.cython_blas``
    (``import scipy.linalg`` later still works and uses this module; only that attribute is
    missing). Commands that load no kernel (``--help``, ``scenes``, ``keys``) never pay for
    it. A missing file or a failed load leaves the import to numba, as before.
    """
    if "scipy.linalg" in sys.modules or "scipy.linalg.cython_blas" in sys.modules:
        return
    try:
        import importlib.machinery
        import importlib.util

        spec = importlib.util.find_spec("scipy")
        folder = Path(spec.submodule_search_locations[0]) / "linalg"
        for suffix in importlib.machinery.EXTENSION_SUFFIXES:
            if (folder / f"cython_blas{suffix}").is_file():
                blas = importlib.util.spec_from_file_location(
                    "scipy.linalg.cython_blas", folder / f"cython_blas{suffix}")
                module = importlib.util.module_from_spec(blas)
                blas.loader.exec_module(module)
                sys.modules["scipy.linalg.cython_blas"] = module
                return
    except Exception:  # noqa: BLE001 - an optimisation only: numba then imports it itself
        pass


def begin():
    """Called at the top of each kernel module (before its first ``@njit(cache=True)``):
    numba's cache directory is read when a function is decorated. Nested kernel imports
    count, so the directory is restored only after the outermost one."""
    global _depth, _saved
    import numba

    if _depth == 0:
        if FAST_BLAS_PROBE:
            load_cython_blas_alone()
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
