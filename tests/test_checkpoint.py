"""Checkpoints survive a kill at every point of a save, and damaged files get a clear error."""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from mori.learning.checkpoint import (
    CheckpointError,
    NoCheckpointError,
    checkpoints,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
)

TEMPLATE = {"w": np.zeros(3, np.float32), "step": np.zeros((), np.int32)}


def _state(value: float) -> dict:
    return {"w": np.full(3, value, np.float32), "step": np.asarray(1, np.int32)}


def _save(directory, step: int, value: float, **kw):
    return save_checkpoint(
        directory,
        step,
        state=_state(value),
        buffers={"x": np.arange(4) * value},
        meta={"value": value},
        **kw,
    )


KILLER = textwrap.dedent(
    """
    import os, signal, sys
    import numpy as np
    from mori.learning.checkpoint import save_checkpoint
    directory, point = sys.argv[1], sys.argv[2]

    def fault(where):
        if where == point:
            os.kill(os.getpid(), signal.SIGKILL)

    def save(step, value, fault=None):
        state = {"w": np.full(3, value, np.float32), "step": np.asarray(int(value), np.int32)}
        save_checkpoint(directory, step, state=state, buffers={"x": np.arange(4) * value},
                        meta={"value": value}, fault=fault)

    save(3, 1.0)
    save(5, 2.0)
    save(5, 3.0, fault)  # a second save at the same step (the first Stage II episode's)
    """
)


@pytest.mark.parametrize("point", ["written", "renamed", "pointed", "cleaned"])
def test_a_kill_at_any_point_of_a_save_leaves_a_complete_checkpoint(tmp_path, point):
    done = subprocess.run([sys.executable, "-c", KILLER, str(tmp_path), point], timeout=120)
    assert done.returncode == -9  # killed where the hook said
    path = latest_checkpoint(tmp_path)  # no warning: the pointer names a complete one
    state, buffers, meta = load_checkpoint(path, TEMPLATE)
    # Before the pointer moved it is the earlier save's; after, the killed save's.
    value = 3.0 if point in ("pointed", "cleaned") else 2.0
    assert meta["value"] == value and meta["step"] == 5
    np.testing.assert_array_equal(state["w"], np.full(3, value))
    np.testing.assert_array_equal(buffers["x"], np.arange(4) * value)
    # The next save clears what the killed one left and keeps the newest two.
    _save(tmp_path, 6, 4.0)
    assert not list(tmp_path.glob(".tmp-*")) and not list(tmp_path.glob(".latest-*"))
    names = [p.name for p in checkpoints(tmp_path)]
    assert len(names) == 2 and names[-1] == "ckpt-000000006"
    assert load_checkpoint(latest_checkpoint(tmp_path), TEMPLATE)[2]["value"] == 4.0


def test_saves_at_one_step_never_touch_the_checkpoint_the_pointer_names(tmp_path):
    first = _save(tmp_path, 7, 1.0)
    second = _save(tmp_path, 7, 2.0)
    third = _save(tmp_path, 7, 3.0)
    assert len({first, second, third}) == 3 and latest_checkpoint(tmp_path) == third
    assert [p.name for p in checkpoints(tmp_path)] == [second.name, third.name]


def test_an_incomplete_checkpoint_falls_back_to_the_previous_one_with_a_warning(tmp_path):
    with pytest.raises(NoCheckpointError):
        latest_checkpoint(tmp_path)
    older = _save(tmp_path, 1, 1.0)
    newer = _save(tmp_path, 2, 2.0)
    (newer / "state.msgpack").unlink()
    with pytest.warns(RuntimeWarning, match="incomplete; using ckpt-000000001"):
        assert latest_checkpoint(tmp_path) == older
    (older / "buffers.npz").unlink()
    with pytest.raises(CheckpointError, match="no complete checkpoint"):
        latest_checkpoint(tmp_path)


@pytest.mark.parametrize(
    ("file", "content", "message"),
    [
        ("state.msgpack", os.urandom(4096), "state.msgpack: not a readable parameter file"),
        ("state.msgpack", "cut", "state.msgpack: not a readable parameter file"),
        ("state.msgpack", "nan", "state.msgpack: non-finite"),
        ("buffers.npz", "cut", "buffers.npz: cannot be read"),
        ("meta.json", b"\xff\xfe{garbage", "meta.json: not readable JSON"),
        ("meta.json", b"[1, 2]", "meta.json: not a JSON object"),
    ],
)
def test_a_damaged_file_is_an_error_that_names_it(tmp_path, file, content, message):
    path = _save(tmp_path, 1, 1.0)
    target = path / file
    if content == "cut":
        target.write_bytes(target.read_bytes()[: target.stat().st_size // 2])
    elif content == "nan":
        save_checkpoint(tmp_path / "nan", 1, state=_state(np.nan), buffers={}, meta={})
        target.write_bytes((tmp_path / "nan" / "ckpt-000000001" / file).read_bytes())
    else:
        target.write_bytes(content)
    with pytest.raises(CheckpointError, match=message):
        load_checkpoint(latest_checkpoint(tmp_path), TEMPLATE)


def test_a_state_of_another_shape_is_blamed_on_another_configuration(tmp_path):
    path = _save(tmp_path, 1, 1.0)
    with pytest.raises(CheckpointError, match="another configuration"):
        load_checkpoint(path, {"w": np.zeros(4, np.float32), "step": np.zeros((), np.int32)})
