"""Writing a small file whole or not at all: ``replace_file``; and the one rule for the
name of a file the package writes: ``name_fault``.

The HDF5 output has its own protocol (``output``, ``h5safe``); this is for the files
around it (plots, scene files, caches), written in one go.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import unicodedata
from pathlib import Path


NAME_RULE = "a file name (UTF-8 text, not ending in '/', no NUL or other control character)"


def name_fault(text: str) -> str | None:
    """What is wrong with ``text`` as the name of a file to write, or None: the same rule
    for ``-o`` and ``output.path``."""
    if not text:
        return "an empty file name"
    if "\x00" in text:
        return f"file name {text!r}: contains a NUL character"
    if any(unicodedata.category(c) == "Cc" for c in text):  # C0, DEL and C1
        return f"file name {text!r}: contains a control character (a newline?)"
    if text.endswith(("/", os.sep)):
        return f"file name {text!r}: ends with '/', which names a folder; give a file name"
    try:
        size = [len(part.encode()) for part in Path(text).parts]
    except UnicodeError:  # bytes no character stands for (a run records its names as text)
        return f"file name {text!r}: not UTF-8 text"
    if max(size, default=0) > 255 or sum(size) > 4000:
        return f"file name {text[:60]!r}...: too long for the file system"
    return None


def replace_file(path, write, suffix=".tmp", keep_mode=True) -> Path:
    """Call ``write(tmp)`` on a fresh temporary file beside ``path``, then rename it onto
    ``path``: a reader sees the old file or the new one, never half of one, and a Ctrl-C or
    a full disk leaves the old file whole (and no temporary file). A symbolic link at
    ``path`` is replaced, not followed (resolve it first to write through it). The new
    file gets the old one's permissions (``keep_mode``), else those of the umask."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        if keep_mode and os.path.isfile(path) and not os.path.islink(path):
            shutil.copymode(path, tmp)
        else:  # mkstemp makes it private (0600); a plain open() would not
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    finally:
        if os.path.lexists(tmp):
            os.unlink(tmp)
    return path
