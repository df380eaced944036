"""Camera frames stored once, shared by every buffer that holds a transition seeing them.

A transition of the end-to-end vision path (``agent.cameras > 0``) sees two observations'
frames, its own and the next one's, and the next step's transition sees that next one again;
a correction sits in D_replay, D_demo and D_success at once. Stored per row, each observation's
frames were kept up to six times (74 KB a transition at three 64 x 64 cameras, in each
buffer). Here a buffer row holds two frame ids into one :class:`FrameStore`, and a frame is
kept while any row refers to it: one copy per observation, whatever the number of buffers.

Frames live in fixed-size chunks allocated as they fill (no up-front allocation of the
buffers' whole capacity, no copy of the store when it grows); a freed slot (no row refers to
it any more: its rows were overwritten) is reused before a new chunk is made.
"""

from __future__ import annotations

import numpy as np

from mori.errors import ConfigError

CHUNK = 1024
"""Frames per chunk: 38 MB at three 64 x 64 RGB cameras."""


class FrameStore:
    """Reference-counted uint8 frames of one shape, ``(cameras, H, W, 3)``."""

    def __init__(self, frame_shape: tuple[int, ...], chunk: int = CHUNK) -> None:
        if chunk < 1:
            raise ConfigError("a frame store's chunk must hold at least one frame")
        self.frame_shape = tuple(int(v) for v in frame_shape)
        self.chunk = int(chunk)
        self._chunks: list[np.ndarray] = []
        self._refs = np.zeros(0, np.int32)
        self._free: list[int] = []

    # -- slots --

    def __len__(self) -> int:
        """Frames held (referred to by a buffer row or a caller's hold)."""
        return int(np.count_nonzero(self._refs))

    @property
    def nbytes(self) -> int:
        """Bytes allocated for frames (whole chunks, held or free)."""
        return sum(c.nbytes for c in self._chunks)

    def _slot(self) -> int:
        if not self._free:
            base = len(self._chunks) * self.chunk
            self._chunks.append(np.empty((self.chunk, *self.frame_shape), np.uint8))
            self._refs = np.concatenate([self._refs, np.zeros(self.chunk, np.int32)])
            self._free = list(range(base + self.chunk - 1, base - 1, -1))
        return self._free.pop()

    def put(self, frames: np.ndarray) -> int:
        """Store ``frames``; returns its id, held once by the caller (:meth:`release` it)."""
        frames = np.asarray(frames)
        if frames.shape != self.frame_shape or frames.dtype != np.uint8:
            raise ConfigError(
                f"frames of shape {frames.shape} ({frames.dtype}): this store holds "
                f"{self.frame_shape} uint8"
            )
        i = self._slot()
        self._chunks[i // self.chunk][i % self.chunk] = frames
        self._refs[i] = 1
        return i

    def retain(self, ids) -> None:
        ids = np.asarray(ids, np.int64).ravel()
        if ids.size and (
            ids.min() < 0 or ids.max() >= self._refs.size or (self._refs[ids] <= 0).any()
        ):
            raise ConfigError("retain: a frame id that the store does not hold")
        np.add.at(self._refs, ids, 1)

    def release(self, ids) -> None:
        """Drop one hold of each id (repeats count); a frame no one holds is freed. Nothing
        changes where an id is not held as often as it is released."""
        ids = np.asarray(ids, np.int64).ravel()
        if ids.size == 0:
            return
        if ids.min() < 0 or ids.max() >= self._refs.size:
            raise ConfigError("release: a frame id outside the store")
        unique, counts = np.unique(ids, return_counts=True)
        if (self._refs[unique] < counts).any():
            raise ConfigError("release: a frame released more often than it was held")
        self._refs[unique] -= counts.astype(np.int32)
        self._free.extend(int(i) for i in unique[self._refs[unique] == 0])

    def gather(self, ids) -> np.ndarray:
        """``(len(ids), *frame_shape)`` uint8: the batch's frames, one copy into the batch."""
        ids = np.asarray(ids, np.int64)
        out = np.empty((ids.size, *self.frame_shape), np.uint8)
        c, o = np.divmod(ids.ravel(), self.chunk)
        for k in np.unique(c):
            sel = c == k
            out[sel] = self._chunks[k][o[sel]]
        return out.reshape(*ids.shape, *self.frame_shape)

    # -- checkpoints --

    def state_dict(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(frames, remapped): the frames ``ids`` refer to, each once, and ``ids`` as indices
        into them (what a checkpoint keeps)."""
        ids = np.asarray(ids, np.int64)
        live, remapped = np.unique(ids, return_inverse=True)
        return self.gather(live), remapped.reshape(ids.shape)

    def check(self, frames, *ids: np.ndarray) -> None:
        """Raise ConfigError unless ``frames`` (a checkpoint's) are uint8 frames of this
        store's shape that every one of ``ids`` indexes."""
        if frames is None:
            raise ConfigError("the buffer state has frame ids and no frames")
        frames = np.asarray(frames)
        if frames.shape[1:] != self.frame_shape or frames.dtype != np.uint8:
            raise ConfigError(
                f"checkpointed frames are {frames.shape[1:]} {frames.dtype}: this store holds "
                f"{self.frame_shape} uint8"
            )
        for i in ids:
            if i.size and (i.min() < 0 or i.max() >= len(frames)):
                raise ConfigError("a checkpointed frame id is outside the checkpoint's frames")

    def load(self, frames: np.ndarray | None = None) -> np.ndarray:
        """Empty the store and fill it with ``frames`` (None: none); returns their ids, each
        held once by the caller (rows :meth:`retain` them, then the caller releases its holds).
        Frames :meth:`check` refuses leave the store as it was."""
        if frames is not None:
            self.check(frames)
        self._chunks, self._refs, self._free = [], np.zeros(0, np.int32), []
        if frames is None:
            return np.zeros(0, np.int64)
        return np.array([self.put(f) for f in frames], np.int64)
