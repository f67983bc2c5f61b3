"""Files are written atomically: to a temporary file beside the target, then renamed over it."""

from __future__ import annotations

import os
import tempfile
import tokenize
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path

NPZ_READ_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, KeyError, UnicodeDecodeError,
                   SyntaxError, tokenize.TokenError, NotImplementedError, RuntimeError)
"""What numpy and zipfile raise on an .npz cut short or corrupted: a flipped byte in a deflated array header
surfaces from numpy's header parser as a SyntaxError or a tokenize.TokenError, before the zip CRC is checked;
one in a zip header as NotImplementedError (an unknown compression method) or RuntimeError (encrypted). A flip in
the zip's metadata that zipfile ignores (a local header's time or CRC copy) leaves the arrays intact, and the
readers check those against their SHA-256 digests."""


def atomic_write(path: str | os.PathLike, write: Callable[[str], None]) -> Path:
    """Call ``write(tmp_path)`` and rename the result to ``path``; on any error the target is untouched and
    the temporary file removed. The file gets the permissions a plain ``open`` would give it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def check_format(header: dict, name: str, version: int, bad) -> None:
    """Refuse a file of another format, or of a format version this reader does not know; ``bad(message)``
    builds the error (naming the file)."""
    if header.get("format") != name:
        raise bad(f"format must be {name!r}, got {header.get('format')!r}")
    if header.get("format_version") != version:
        raise bad(f"format_version {header.get('format_version')!r} is not supported (this reader knows "
                  f"{version}); read it with the agpnet-taichi version that wrote it "
                  f"({header.get('agpnet_version')!r})")
