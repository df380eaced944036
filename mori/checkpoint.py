"""Atomic checkpoints: every parameter, optimiser state, RNG and buffer, and an exact resume.

A checkpoint is a folder ``ckpt-<step>`` holding ``state.msgpack`` (the agent's pytree, flax
serialisation), ``buffers.npz`` and ``meta.json``. It is written under a temporary name, flushed,
and renamed into place; only then is the ``latest`` pointer replaced (also by rename). A crash at
any moment leaves the previous checkpoint and pointer intact.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import flax.serialization
import numpy as np

from mori.errors import MoriError

LATEST = "latest"


class CheckpointError(MoriError):
    """No readable checkpoint where one was expected."""


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def save_checkpoint(
    directory: Path,
    step: int,
    *,
    state: Any,
    buffers: dict[str, np.ndarray],
    meta: dict[str, Any],
    keep: int = 2,
) -> Path:
    """Write checkpoint ``step`` into ``directory``; keeps the newest ``keep`` checkpoints."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    final = directory / f"ckpt-{step:09d}"
    tmp = directory / f".tmp-{uuid.uuid4().hex}"
    tmp.mkdir()
    _write(tmp / "state.msgpack", flax.serialization.to_bytes(state))
    with open(tmp / "buffers.npz", "wb") as f:
        np.savez(f, **buffers)
        f.flush()
        os.fsync(f.fileno())
    _write(tmp / "meta.json", json.dumps({"step": step, **meta}).encode())
    _fsync_dir(tmp)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    pointer_tmp = directory / f".{LATEST}-{uuid.uuid4().hex}"
    _write(pointer_tmp, final.name.encode())
    os.replace(pointer_tmp, directory / LATEST)
    _fsync_dir(directory)
    old = sorted(p for p in directory.glob("ckpt-*") if p.is_dir())[:-keep]
    for p in old:
        shutil.rmtree(p, ignore_errors=True)
    return final


def latest_checkpoint(directory: Path) -> Path:
    directory = Path(directory)
    pointer = directory / LATEST
    if not pointer.exists():
        raise CheckpointError(f"no checkpoint in {directory} (no {LATEST!r} file)")
    path = directory / pointer.read_text().strip()
    if not (path / "meta.json").exists():
        raise CheckpointError(f"{LATEST!r} in {directory} names {path.name}, which is incomplete")
    return path


def load_checkpoint(path: Path, template_state: Any) -> tuple[Any, dict[str, np.ndarray], dict]:
    """(state, buffers, meta) of a checkpoint folder, the state shaped like ``template_state``."""
    path = Path(path)
    try:
        state = flax.serialization.from_bytes(template_state, (path / "state.msgpack").read_bytes())
    except ValueError as exc:  # a field added or removed since it was written
        raise MoriError(
            f"{path} does not match this version's agent state ({exc}): it was written by "
            "another version of mori or for another configuration"
        ) from exc
    with np.load(path / "buffers.npz") as z:
        buffers = {k: z[k] for k in z.files}
    meta = json.loads((path / "meta.json").read_text())
    return state, buffers, meta
