"""Output paths checked before any work: the command line and the studies fail early.

A run that computes for a minute and then cannot write its result wastes the minute;
these checks raise :class:`OutputPathError` (one line naming the option) first.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from .exceptions import OutputPathError


def _nearest_existing(path: Path) -> Path:
    """``path`` itself or its nearest ancestor that exists."""
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _check_creatable(folder: Path, flag: str) -> None:
    """Raise unless ``folder`` is a writable folder or can be created."""
    base = _nearest_existing(folder)
    if not base.is_dir():
        raise OutputPathError(f"{flag}: cannot create folder {folder}: {base} is a file")
    if not os.access(base, os.W_OK | os.X_OK):
        what = "folder" if base == folder else f"folder {folder}: its parent"
        raise OutputPathError(f"{flag}: cannot write into {what} {base} (permission denied)")
    # Permission bits do not tell everything (root, read-only or virtual file systems such
    # as /proc): try it, with a temporary file removed at once.
    try:
        with tempfile.TemporaryFile(dir=base):
            pass
    except OSError as e:
        what = "folder" if base == folder else f"folder {folder}: its parent"
        raise OutputPathError(f"{flag}: cannot write into {what} {base} ({e.strerror or e})") from e


def check_output_file(path: str | Path, flag: str) -> Path:
    """Check that a file can be written at ``path`` (its folder may not exist yet).

    Args:
        path: The output file.
        flag: The option that named it (``--json``), for the message.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        OutputPathError: ``path`` is a folder, its folder is a file or cannot be created,
            or it is not writable.
    """
    p = Path(path)
    if p.is_dir():
        raise OutputPathError(f"{flag}: {p} is a folder; give a file name")
    if p.exists() and not os.access(p, os.W_OK):
        raise OutputPathError(f"{flag}: cannot overwrite {p} (permission denied)")
    _check_creatable(p.parent if str(p.parent) else Path("."), flag)
    return p


def check_output_dir(path: str | Path, flag: str, force: bool = True) -> Path:
    """Check that ``path`` is (or can be created as) a writable folder.

    Args:
        path: The output folder.
        flag: The option that named it (``--out``), for the message.
        force: Accept an existing non-empty folder (its files are overwritten); False
            refuses it and names ``--force``.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        OutputPathError: ``path`` is a file, cannot be created, is not writable, or is a
            non-empty folder and ``force`` is False.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputPathError(f"{flag}: {p} is a file; give a folder")
    _check_creatable(p, flag)
    if not force and p.is_dir() and any(p.iterdir()):
        raise OutputPathError(
            f"{flag}: {p} exists and is not empty; pass --force to overwrite it, or choose "
            "another folder"
        )
    return p
