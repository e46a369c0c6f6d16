"""The file rules of a synthetic dataset folder, shared by the generator (``cache``) and the writers
(``write_kitti``, ``write_nuscenes``): every file is written under a temporary name and renamed into
place, temporaries a killed run left are removed, the state lives in ``STATE_DIR``, and the last
frames are the validation split.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from ragno.errors import ConfigError

#: The folder of the generator's own state (lock, per-frame fragments) inside a dataset folder.
STATE_DIR = ".ragno_synth"
#: The suffix of a file being written (``<name>.<pid>.ragno-tmp``): a file without it is complete.
TMP_SUFFIX = ".ragno-tmp"


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` under a temporary name in the same folder, then rename it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}{TMP_SUFFIX}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_text_if_changed(path: Path, text: str) -> bool:
    """``write_atomic`` unless ``path`` already holds ``text``; returns whether it wrote."""
    if path.is_file() and path.read_text() == text:
        return False
    write_atomic(path, text.encode())
    return True


def remove_temporaries(root: Path) -> int:
    """Delete the temporary files (and folders) a killed run left under ``root``; returns how many."""
    stale = [p for p in root.rglob(f"*{TMP_SUFFIX}") if not any(TMP_SUFFIX in q.name for q in p.parents)]
    for p in stale:
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    return len(stale)


def split_frames(frames: int, val_fraction: float) -> tuple[range, range]:
    """(train, val) frame indices: the last ``round(frames * val_fraction)`` frames are val.

    Frames are independent random scenes, so the last ones are as good a sample as any.
    """
    if not 0.0 <= val_fraction <= 1.0:
        raise ConfigError(f"val_fraction={val_fraction} must lie in [0, 1]")
    n_val = int(round(frames * val_fraction))
    return range(0, frames - n_val), range(frames - n_val, frames)
