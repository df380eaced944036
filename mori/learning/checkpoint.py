"""Atomic checkpoints: every parameter, optimiser state, RNG and buffer, and an exact resume.

A checkpoint is a folder ``ckpt-<step>`` (``ckpt-<step>-<k>`` for the k-th further save at the
same step) holding ``state.msgpack`` (the agent's pytree, flax serialisation), ``buffers.npz``
and ``meta.json``, and ``average.msgpack`` where the learner keeps averaged parameters
(``learner.policy_average``). A save writes a new folder under a temporary name, flushes it
and renames it into place, then replaces the ``latest`` pointer (also by rename), and only
then removes older checkpoints; it never deletes or overwrites the folder the pointer names.
A kill at any moment leaves the pointer on a complete checkpoint, and the next save clears
what the killed one left.

Reading checks that a checkpoint has every file before using it, and falls back, with a
warning, to the newest complete one where the pointer's is not. A file that is there but cannot
be read (cut short, garbage, non-finite parameters, the wrong shapes) is a
:class:`CheckpointError` naming that file.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import uuid
import warnings
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import flax.serialization
import jax
import numpy as np

from mori.errors import MoriError

LATEST = "latest"
FILES = ("state.msgpack", "buffers.npz", "meta.json")
POLICY = "policy.msgpack"
"""A kept policy: the agent's parameters alone (no optimiser state, targets or buffers)."""
AVERAGE = "average.msgpack"
"""In a checkpoint: the averaged parameters evaluations act with (:func:`save_policy`'s format)."""
_NAME = re.compile(r"^ckpt-(\d+)(?:-(\d+))?$")

FaultHook = Callable[[str], None]
"""Called with the name of each point of a save ("written", "renamed", "pointed", "cleaned"):
tests kill the process there."""


class CheckpointError(MoriError):
    """No readable checkpoint where one was expected, or a checkpoint file that is damaged."""


class NoCheckpointError(CheckpointError):
    """The folder holds no checkpoint at all (a run killed before its first save)."""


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


def _order(path: Path) -> tuple[int, int]:
    m = _NAME.match(path.name)
    return (int(m.group(1)), int(m.group(2) or 0)) if m else (-1, -1)


def checkpoints(directory: Path) -> list[Path]:
    """The checkpoint folders in ``directory``, oldest first (by step, then save order)."""
    found = [p for p in Path(directory).glob("ckpt-*") if p.is_dir() and _NAME.match(p.name)]
    return sorted(found, key=_order)


def _clear_leftovers(directory: Path) -> None:
    """What killed saves left: temporary folders and pointer files."""
    for p in directory.glob(".tmp-*"):
        shutil.rmtree(p, ignore_errors=True)
    for p in directory.glob(f".{LATEST}-*"):
        p.unlink(missing_ok=True)


def save_checkpoint(
    directory: Path,
    step: int,
    *,
    state: Any,
    buffers: dict[str, np.ndarray],
    meta: dict[str, Any],
    average: Any | None = None,
    keep: int = 2,
    fault: FaultHook | None = None,
) -> Path:
    """Write checkpoint ``step`` into ``directory``; keeps the newest ``keep`` checkpoints.
    ``average``: averaged parameters to keep beside the state (``AVERAGE``)."""
    if keep < 1:
        raise MoriError("keep must be >= 1")
    fault = fault or (lambda _point: None)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    _clear_leftovers(directory)
    same_step = [_order(p)[1] for p in checkpoints(directory) if _order(p)[0] == step]
    name = f"ckpt-{step:09d}" + (f"-{max(same_step) + 1}" if same_step else "")
    final = directory / name
    tmp = directory / f".tmp-{uuid.uuid4().hex}"
    tmp.mkdir()
    _write(tmp / "state.msgpack", flax.serialization.to_bytes(state))
    with open(tmp / "buffers.npz", "wb") as f:
        np.savez(f, **buffers)
        f.flush()
        os.fsync(f.fileno())
    if average is not None:
        _write(tmp / AVERAGE, _params_bytes(average))
    _write(tmp / "meta.json", json.dumps({"step": step, **meta}).encode())
    _fsync_dir(tmp)
    fault("written")
    os.replace(tmp, final)
    _fsync_dir(directory)
    fault("renamed")
    pointer_tmp = directory / f".{LATEST}-{uuid.uuid4().hex}"
    _write(pointer_tmp, final.name.encode())
    os.replace(pointer_tmp, directory / LATEST)
    _fsync_dir(directory)
    fault("pointed")
    for old in [p for p in checkpoints(directory) if p != final][: -(keep - 1) or None]:
        shutil.rmtree(old, ignore_errors=True)
    fault("cleaned")
    return final


def is_complete(path: Path) -> bool:
    return all((Path(path) / f).is_file() for f in FILES)


def latest_checkpoint(directory: Path) -> Path:
    """The checkpoint the ``latest`` pointer names, or, where that one is missing or lacks a
    file, the newest complete one (with a warning)."""
    directory = Path(directory)
    pointer = directory / LATEST
    named = None
    if pointer.is_file():
        try:
            named = directory / pointer.read_text().strip()
        except (OSError, UnicodeDecodeError):
            named = None
    if named is not None and _NAME.match(named.name) and is_complete(named):
        return named
    found = checkpoints(directory)
    if not found and named is None:
        raise NoCheckpointError(f"no checkpoint in {directory}")
    complete = [p for p in found if is_complete(p)]
    if not complete:
        raise CheckpointError(
            f"no complete checkpoint in {directory}: every ckpt-* folder lacks one of {FILES}"
        )
    why = "no readable pointer" if named is None else f"{LATEST!r} names {named.name}, incomplete"
    warnings.warn(f"{directory}: {why}; using {complete[-1].name}", RuntimeWarning, stacklevel=2)
    return complete[-1]


def _check_like(template: Any, state: Any, file: Path) -> None:
    """Every leaf of ``state`` has its template's shape and dtype, and is finite."""
    t_leaves, t_def = jax.tree.flatten(template)
    leaves, tree = jax.tree.flatten(state)
    if tree != t_def:
        raise CheckpointError(f"{file}: its tree differs from this version's agent state")
    for t, x in zip(t_leaves, leaves, strict=True):
        x = np.asarray(x)
        if x.shape != np.shape(t) or x.dtype != np.asarray(t).dtype:
            raise CheckpointError(
                f"{file}: a parameter of shape {x.shape} {x.dtype} where this configuration has "
                f"{np.shape(t)} {np.asarray(t).dtype}: written for another configuration"
            )
        if np.issubdtype(x.dtype, np.floating) and not np.all(np.isfinite(x)):
            raise CheckpointError(f"{file}: non-finite (NaN or inf) parameters")


def _read_msgpack(file: Path) -> dict:
    """The state dictionary in a flax msgpack file, or a CheckpointError naming the file."""
    try:
        raw = flax.serialization.msgpack_restore(file.read_bytes())
    except OSError as exc:
        raise CheckpointError(f"{file}: cannot be read ({exc.strerror or exc})") from exc
    except Exception as exc:  # msgpack raises its own types for cut and garbage input
        raise CheckpointError(
            f"{file}: not a readable parameter file ({type(exc).__name__}): cut short or damaged"
        ) from exc
    if not isinstance(raw, dict):
        raise CheckpointError(f"{file}: not a parameter file (no state dictionary)")
    return raw


def load_checkpoint(path: Path, template_state: Any) -> tuple[Any, dict[str, np.ndarray], dict]:
    """(state, buffers, meta) of a checkpoint folder, the state shaped like ``template_state``."""
    path = Path(path)
    file = path / "state.msgpack"
    raw = _read_msgpack(file)
    try:
        state = flax.serialization.from_state_dict(template_state, raw)
    except (ValueError, KeyError, TypeError) as exc:  # a field added or removed since
        raise CheckpointError(
            f"{file} does not match this version's agent state ({exc}): it was written by "
            "another version of mori or for another configuration"
        ) from exc
    _check_like(template_state, state, file)
    file = path / "buffers.npz"
    try:
        with np.load(file, allow_pickle=False) as z:
            buffers = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise CheckpointError(
            f"{file}: cannot be read ({type(exc).__name__}: {exc}): cut short or damaged"
        ) from exc
    file = path / "meta.json"
    try:
        meta = json.loads(file.read_bytes().decode("utf-8"))
    except (OSError, ValueError) as exc:  # UnicodeDecodeError and JSONDecodeError included
        raise CheckpointError(f"{file}: not readable JSON ({type(exc).__name__})") from exc
    if not isinstance(meta, dict):
        raise CheckpointError(f"{file}: not a JSON object")
    return state, buffers, meta


def _params_bytes(params: Any) -> bytes:
    """A parameter pytree as a policy file holds it (:func:`load_policy` reads it)."""
    return flax.serialization.to_bytes(jax.tree.map(np.asarray, params))


def save_policy(path: Path, params: Any) -> Path:
    """Write ``params`` (a pytree of arrays) to ``path``, atomically: a policy to keep and
    evaluate, a fraction of a checkpoint's size."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{uuid.uuid4().hex}")
    _write(tmp, _params_bytes(params))
    os.replace(tmp, path)
    _fsync_dir(path.parent)
    return path


def load_policy(path: Path, template_params: Any) -> Any:
    """The parameters in a :func:`save_policy` file, shaped like ``template_params`` and
    checked leaf by leaf (shape, dtype, finite)."""
    path = Path(path)
    raw = _read_msgpack(path)
    try:
        params = flax.serialization.from_state_dict(template_params, raw)
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(
            f"{path} does not match this configuration's policy ({exc}): written by another "
            "version of mori or for another configuration"
        ) from exc
    _check_like(template_params, params, path)
    return params
