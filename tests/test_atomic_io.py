"""Atomic writes: a failed write keeps the old file, concurrent writers never share a temporary file."""

import json
import threading

import numpy as np
import pytest

from lerobot_hiervla.atomic_io import atomic_write, atomic_write_text


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "state.json"
    atomic_write_text(path, '{"step": 1}')

    def half_then_crash(tmp):
        tmp.write_text('{"step": 2, "trunc')
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, half_then_crash)
    assert json.loads(path.read_text()) == {"step": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["state.json"]


def test_concurrent_writers_and_a_reader_only_ever_see_whole_files(tmp_path):
    path = tmp_path / "stats.json"
    atomic_write_text(path, json.dumps({"writer": -1, "pad": ""}))
    errors, stop = [], threading.Event()

    def write(i):
        try:
            for n in range(40):  # big enough that a shared temporary file would interleave writes
                atomic_write_text(path, json.dumps({"writer": i, "n": n, "pad": "x" * 20000}))
        except Exception as err:  # noqa: BLE001 - reported to the main thread below
            errors.append(err)

    def read():
        while not stop.is_set():
            try:
                json.loads(path.read_text())
            except Exception as err:  # noqa: BLE001
                errors.append(err)

    reader = threading.Thread(target=read)
    reader.start()
    writers = [threading.Thread(target=write, args=(i,)) for i in range(6)]
    for t in writers:
        t.start()
    for t in writers:
        t.join()
    stop.set()
    reader.join()
    assert not errors, errors[:3]
    assert json.loads(path.read_text())["writer"] in range(6)
    assert [p.name for p in tmp_path.iterdir()] == ["stats.json"]


def test_npz_episodes_land_under_their_own_name(tmp_path):
    from lerobot_hiervla.libero.demos_cli import _savez

    path = tmp_path / "libero_object_t0_i10.npz"
    arrays = {"action": np.arange(14.0).reshape(2, 7), "observation.state": np.zeros((2, 8))}
    atomic_write(path, lambda tmp: _savez(tmp, arrays))
    assert [p.name for p in tmp_path.iterdir()] == [path.name]
    with np.load(path) as saved:
        np.testing.assert_array_equal(saved["action"], arrays["action"])
        assert saved["observation.state"].shape == (2, 8)
