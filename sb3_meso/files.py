"""
Writing files durably and atomically, and finding symbolic links, for the report, the results store and the exact
checkpoints alike. Standard library only, so that each of them imports it without loading the others' libraries.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path

# How the temporary file of a write ends: a kill between its creation and its rename leaves one, which no reader takes
# for a file of its folder
TEMPORARY_SUFFIX = ".tmp"


def write_file(path: Path, data: bytes) -> None:
    """
    Write ``path`` anew: into a temporary file beside it, fsynced, then renamed over it. No reader ever sees half a
    file, and a kill or a full disk leaves the previous content whole. A symbolic link in its place is replaced, not
    followed (a crafted folder cannot make the write land elsewhere). The folder itself is not fsynced: where the
    rename must survive a power cut too, call :func:`sync_folder` after.

    :param path: the file
    :param data: its content
    """
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}{TEMPORARY_SUFFIX}")
    # O_EXCL: the temporary name is created here, never an existing file or a link planted under that name
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as file:
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except BaseException:
        # A full disk must not leave a cut (often empty) temporary file behind
        tmp.unlink(missing_ok=True)
        raise


def sync_folder(path: Path) -> None:
    """
    fsync the folder ``path``: the renames and removals of its entries so far survive a power cut.

    :param path: the folder
    """
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def links_below(folder: Path) -> list[Path]:
    """
    The symbolic links anywhere below ``folder`` (not ``folder`` itself), found without following any.

    :param folder: the folder to search (none are found if it is not a real folder)
    :return: the links, sorted
    """
    found = []
    for parent, folders, files in os.walk(folder, followlinks=False):
        # os.walk lists a link to a folder among the folders, and does not enter it
        found += [Path(parent, name) for name in [*folders, *files] if Path(parent, name).is_symlink()]
    return sorted(found)
