"""Opening HDF5 files that may be live, killed, truncated or not HDF5 at all, quickly.

A file whose SWMR writer is alive or was killed carries a "open for write" flag that a
plain ``h5py.File(path)`` refuses; it opens only as a SWMR reader. A SWMR reader retries
every metadata read whose checksum fails (100 times, with pauses), so a truncated or
damaged file makes it hang for minutes. h5py does not expose HDF5's
``H5Pset_metadata_read_attempts``, so ``open_read`` calls it through ctypes on the
libhdf5 that h5py itself loaded, to fail at the first bad checksum; where that library
cannot be found (not Linux), SWMR reads keep HDF5's default.
"""

from __future__ import annotations

import ctypes
import errno
import functools
import os
import stat
from pathlib import Path

import h5py

from .errors import OutputError
from .files import name_fault
from .lock import real_path

SIGNATURE = b"\x89HDF\r\n\x1a\n"


@functools.lru_cache(maxsize=1)
def _libhdf5():
    try:
        with open("/proc/self/maps") as maps:
            paths = {line.split()[-1] for line in maps if "libhdf5" in line
                     and "hdf5_hl" not in line and line.rstrip().endswith(tuple("0123456789o"))}
        for p in sorted(paths):
            lib = ctypes.CDLL(p)
            if hasattr(lib, "H5Pset_metadata_read_attempts"):
                return lib
    except OSError:
        pass
    return None


def check_hdf5(path) -> Path:
    """``path`` as a Path if it is an existing, non-empty HDF5 file; OutputError otherwise."""
    path = checked_path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise OutputError(f"'{path}': no such file") from None
    except OSError as err:
        raise OutputError(f"cannot read '{path}': {err.strerror}") from None
    if stat.S_ISDIR(st.st_mode):
        raise OutputError(f"'{path}' is a directory, not an output file")
    if not stat.S_ISREG(st.st_mode):
        raise OutputError(f"'{path}' is not a regular file (a pipe or a device), so not an "
                          "output file")
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
    except OSError as err:
        raise OutputError(f"cannot read '{path}': {err.strerror}") from None
    if not head:
        raise OutputError(f"'{path}' is empty, not a stzfield output file")
    if head != SIGNATURE:
        raise OutputError(f"'{path}' is not an HDF5 file, so not a stzfield output file")
    return path


def checked_path(path) -> Path:
    """``path`` as a Path, with symlinks resolved (``lock.real_path``); OutputError for a
    name that ``files.name_fault`` refuses or a symlink that leads nowhere."""
    text = str(path)
    fault = name_fault(text)
    if fault:
        raise OutputError(fault)
    if os.path.islink(text):
        try:
            os.path.realpath(text, strict=True)
        except OSError as err:
            if err.errno == errno.ELOOP:
                raise OutputError(f"'{text}' is a symlink loop (it never reaches a file)") from None
    real = real_path(text)
    if real != Path(text) and not real.parent.is_dir():  # a link into a folder that is not there
        raise OutputError(f"'{text}' is a symlink to '{real}', whose folder does not exist")
    return real


def open_read(path) -> tuple[h5py.File, bool]:
    """(open h5py file, opened_as_swmr_reader). A file that a plain open refuses (its
    writer is alive, was killed, or stopped on a write error that left the file shorter
    than its superblock says) is opened as a SWMR reader; any damage is an OutputError
    naming the file."""
    path = check_hdf5(path)
    try:
        return h5py.File(path, "r"), False
    except OSError as err:
        plain = err
    fapl = h5py.h5p.create(h5py.h5p.FILE_ACCESS)
    fapl.set_libver_bounds(h5py.h5f.LIBVER_LATEST, h5py.h5f.LIBVER_LATEST)
    lib = _libhdf5()
    if lib is not None:
        lib.H5Pset_metadata_read_attempts(ctypes.c_int64(fapl.id), ctypes.c_uint(1))
    try:
        fid = h5py.h5f.open(str(path).encode(), h5py.h5f.ACC_RDONLY | h5py.h5f.ACC_SWMR_READ,
                            fapl=fapl)
    except OSError:
        raise OutputError(f"'{path}' is damaged and cannot be opened ({_reason(plain)})") from None
    f = h5py.File(fid)
    status = f.attrs.get("status", b"")
    if "truncated file" in str(plain) and (status.decode() if isinstance(status, bytes)
                                           else str(status)) == "complete":
        f.close()  # a writer that closed it complete left it whole: cut short since
        raise OutputError(f"'{path}' is damaged: shorter than its HDF5 superblock says "
                          "(truncated after it was written complete)")
    return f, True


def _reason(err: Exception) -> str:
    text = str(err).split("(", 1)[-1].rstrip(")") if "(" in str(err) else str(err)
    return text.strip() or type(err).__name__
