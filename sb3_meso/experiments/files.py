"""Writing the report's files: each written anew, atomically, never through a link in its place."""

from __future__ import annotations

import os
import secrets
from pathlib import Path


def write_file(path: Path, data: bytes) -> None:
    """
    Write ``path`` anew: into a temporary file beside it, then renamed over it. A symbolic link in its place is so
    replaced, not followed (a crafted results folder cannot make the report overwrite a file elsewhere), and no
    reader ever sees half a file.

    :param path: the file
    :param data: its content
    """
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    # O_EXCL: the temporary name is created here, never an existing file or a link planted under that name
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as file:
            file.write(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
