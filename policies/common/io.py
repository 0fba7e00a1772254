"""Crash-safe directory writes and strict safetensors reading (never pickle)."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import torch
from safetensors.torch import load_file

__all__ = ["atomic_write_dir", "cpu_state_dict", "read_safetensors"]


def atomic_write_dir(target: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Build a directory with ``write(tmp)`` next to ``target``, then swap it into place.

    The old ``target`` stays complete until the swap, so an interrupted write (crash, full disk,
    Ctrl-C) leaves the previous checkpoint intact and only a hidden ``.<name>.tmp-*`` folder
    behind. Entries of the old directory that the new write does not produce (for example the
    trainer's ``train_state/`` when a user calls ``save_pretrained`` on a training output) are
    copied over, so they are not lost. Where the OS cannot exchange two directories atomically
    the swap is two renames; a crash between them leaves the previous copy at
    ``.<name>.old-*`` beside the target.
    """
    target = Path(target)
    if target.exists() and not target.is_dir():
        raise NotADirectoryError(f"{target} exists and is not a directory; choose another path")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
    try:
        # demos.io is stdlib-only; imported here so that importing policies loads no env code.
        from demos.io import swap_into_place

        write(tmp)
        if target.exists():
            for entry in target.iterdir():
                if not (tmp / entry.name).exists():
                    if entry.is_dir():
                        shutil.copytree(entry, tmp / entry.name)
                    else:
                        shutil.copy2(entry, tmp / entry.name)
        previous = swap_into_place(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if previous is not None:
        shutil.rmtree(previous, ignore_errors=True)
    return target


def cpu_state_dict(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """``module.state_dict()`` as contiguous CPU tensors, ready for ``safetensors.save_file``."""
    return {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}


def read_safetensors(path: Path, what: str) -> dict[str, torch.Tensor]:
    """Load a safetensors file, turning every failure into an error that names the file."""
    if not path.is_file():
        raise FileNotFoundError(f"{what}: {path} is missing (expected a safetensors file)")
    try:
        return load_file(path)
    except Exception as exc:  # safetensors raises its own error types for corrupt headers/data
        raise ValueError(
            f"{what}: {path} is not a readable safetensors file ({type(exc).__name__}: {exc}); "
            "the checkpoint is corrupted or was written incompletely - re-save or retrain it"
        ) from exc
