"""The seal of a table file: a digest of its bytes in the HDF5 user block, checked before parsing.

The first :data:`USERBLOCK` bytes of an HDF5 file created with that user block size are skipped by
HDF5. :func:`seal` writes ``gpi_jax table\\nsha256 <64 hex digits>\\n`` and zeros there, the
SHA-256 of every byte after the block; :func:`check_seal` recomputes it. A damaged or changed
file is then refused before the HDF5 library reads it (some corruptions crash that library).
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["USERBLOCK", "check_seal", "file_digest", "is_sealed", "seal"]

USERBLOCK = 512
_SEAL_MAGIC = b"gpi_jax table\nsha256 "
_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def file_digest(path: Path) -> str:
    """SHA-256 of every byte of ``path`` after the user block, read in slabs."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        fh.seek(USERBLOCK)
        while chunk := fh.read(1 << 24):
            h.update(chunk)
    return h.hexdigest()


def seal(path: Path) -> None:
    """Writes the seal (the digest of the rest of the file) into the user block of ``path``."""
    block = (_SEAL_MAGIC + file_digest(path).encode() + b"\n").ljust(USERBLOCK, b"\0")
    with open(path, "r+b") as fh:
        fh.write(block)


def is_sealed(path: Path) -> bool:
    """Whether ``path`` starts with a gpi_jax table's seal (its digest is not checked)."""
    try:
        with open(path, "rb") as fh:
            return fh.read(len(_SEAL_MAGIC)) == _SEAL_MAGIC
    except OSError:
        return False


def check_seal(path: Path, error: type[Exception] = ValueError) -> None:
    """Raises ``error`` (naming the problem) unless the seal of ``path`` matches its bytes."""
    with open(path, "rb") as fh:
        block = fh.read(USERBLOCK)
    where = f"table file {str(path)!r}"
    if block.startswith(_HDF5_SIGNATURE):
        raise error(f"{where} has no seal: it was written by an older gpi_jax (format 2 or 1) or by "
                         "another program; solve again")
    n = len(_SEAL_MAGIC)
    digest = block[n:n + 64]
    if len(block) < USERBLOCK or not block.startswith(_SEAL_MAGIC) or block[n + 64:] != b"\n".ljust(
            USERBLOCK - n - 64, b"\0"):
        raise error(f"{where} is not a gpi_jax table (no seal in its first {USERBLOCK} bytes), or it is "
                         "damaged there")
    if digest.decode("ascii", "replace") != file_digest(path):
        raise error(f"{where}: seal mismatch (the file was changed, truncated or damaged after it was "
                         "written)")
