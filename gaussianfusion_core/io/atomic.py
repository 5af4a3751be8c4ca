"""Atomic product writing: write beside the target under a temporary name, then rename."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator


def _process_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


#: The modes a plain ``open`` would give (files 0o666, folders 0o777, less the umask): temporary
#: files and folders are created private (0o600 / 0o700), which a shared products root cannot read.
FILE_MODE = 0o666 & ~_process_umask()
FOLDER_MODE = 0o777 & ~_process_umask()


@contextlib.contextmanager
def atomic_path(target: str | Path) -> Iterator[Path]:
    """Yield a temporary path with the target's suffix; rename it onto ``target`` on success.

    On any exception the temporary file is removed and an existing ``target`` is left intact.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(
        prefix=f".{target.stem}.", suffix=target.suffix, dir=target.parent
    )
    os.close(handle)
    temporary_path = Path(temporary)
    try:
        yield temporary_path
        os.chmod(temporary_path, FILE_MODE)
        os.replace(temporary_path, target)
    finally:
        temporary_path.unlink(missing_ok=True)


#: A folder set aside while its successor is swapped in: ``.<name>.retired`` beside it.
RETIRED = ".retired"


def replace_folder(staging: Path, folder: Path) -> None:
    """Put the folder ``staging`` in ``folder``'s place: the previous one is set aside first
    (``.<name>.retired``) and removed after, so a crash leaves the old folder or the new one,
    whole, and at worst the set-aside one beside it."""
    retired = folder.with_name(f".{folder.name}{RETIRED}")
    shutil.rmtree(retired, ignore_errors=True)
    if folder.exists():
        os.replace(folder, retired)
    os.replace(staging, folder)
    shutil.rmtree(retired, ignore_errors=True)


@contextlib.contextmanager
def atomic_folder(folder: str | Path) -> Iterator[Path]:
    """Yield an empty staging folder beside ``folder``; on success it takes ``folder``'s place
    (``replace_folder``). On any exception it is removed and an earlier ``folder`` is left intact."""
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    os.chmod(staging, FOLDER_MODE)
    try:
        yield staging
        replace_folder(staging, folder)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
