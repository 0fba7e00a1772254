"""Crash-safe directory replacement, shared by dataset writing and policy checkpoints."""

from __future__ import annotations

import ctypes
import os
import uuid
from pathlib import Path

__all__ = ["swap_into_place"]


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two directories with Linux ``renameat2(RENAME_EXCHANGE)``, if available."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (AttributeError, OSError, TypeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    return renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0


def swap_into_place(new: Path, target: Path) -> Path | None:
    """Move the finished directory ``new`` to ``target``; returns where the previous ``target``
    now is (for the caller to delete), or None when there was none.

    The previous ``target`` stays complete until the swap: an atomic exchange where the OS has
    one, else two renames, between which a crash leaves it at ``.<name>.old-*`` beside
    ``target``."""
    if not target.exists():
        os.rename(new, target)
        return None
    if _exchange(new, target):
        return new
    backup = target.with_name(f".{target.name}.old-{uuid.uuid4().hex[:8]}")
    os.rename(target, backup)
    try:
        os.rename(new, target)
    except BaseException:
        os.rename(backup, target)  # put the previous version back
        raise
    return backup
