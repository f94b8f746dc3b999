"""Atomic writes never leave a half-written file; JSON conversion of numpy values."""

from __future__ import annotations

import json
import math
import os
import stat

import numpy as np
import pytest

from ni4c_learn.io import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    current_umask,
    to_jsonable,
)


class Unserialisable:
    def __repr__(self) -> str:
        return "<odd>"


def test_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "sub" / "model.json"
    atomic_write_json(path, {"a": 1})
    with pytest.raises(TypeError):
        atomic_write_bytes(path, "not bytes")  # fails inside the write
    assert json.loads(path.read_text()) == {"a": 1}
    assert sorted(p.name for p in path.parent.iterdir()) == ["model.json"]


def test_to_jsonable_converts_numpy_and_non_finite_values():
    obj = {
        "arr": np.arange(3, dtype=np.int64),
        "f": np.float32(0.5),
        "nan": float("nan"),
        "inf": np.inf,
        "b": np.bool_(True),
        "eig": np.array([1 + 2j, 3 - 1j]),
        "real_eig": np.array([1 + 0j, 2 + 0j]),
        "t": (1, 2),
        "odd": Unserialisable(),
    }
    out = to_jsonable(obj)
    assert out == {
        "arr": [0, 1, 2],
        "f": 0.5,
        "nan": None,
        "inf": None,
        "b": True,
        "eig": {"real": [1.0, 3.0], "imag": [2.0, -1.0]},
        "real_eig": [1.0, 2.0],
        "t": [1, 2],
        "odd": "<odd>",
    }
    json.dumps(out, allow_nan=False)  # strict JSON
    assert not any(isinstance(v, float) and math.isnan(v) for v in out.values())


@pytest.fixture
def umask():
    """Set the process umask for one test and restore it afterwards."""
    old = os.umask(0o022)
    os.umask(old)

    def set_(mask: int) -> None:
        os.umask(mask)

    yield set_
    os.umask(old)


@pytest.mark.skipif(os.name != "posix", reason="POSIX file modes")
@pytest.mark.parametrize("mask", [0o022, 0o002, 0o077, 0o027])
def test_atomic_writes_respect_the_umask(tmp_path, umask, mask):
    umask(mask)
    expected = 0o666 & ~mask
    plain = tmp_path / "plain.txt"
    with open(plain, "w") as fh:  # what open() gives a new file
        fh.write("x")
    assert stat.S_IMODE(plain.stat().st_mode) == expected
    for name, write in [
        ("table.csv", lambda p: atomic_write_text(p, "a,b\n")),
        ("fig.png", lambda p: atomic_write_bytes(p, b"\x89PNG")),
        ("model.json", lambda p: atomic_write_json(p, {"a": 1})),
    ]:
        path = tmp_path / "out" / name
        write(path)
        assert stat.S_IMODE(path.stat().st_mode) == expected, name
        write(path)  # overwriting an existing file gives the same mode
        assert stat.S_IMODE(path.stat().st_mode) == expected, name
    assert current_umask() == mask  # reading the umask left it unchanged


@pytest.mark.skipif(os.name != "posix", reason="POSIX file modes")
def test_umask_fallback_without_proc(tmp_path, umask, monkeypatch):
    """Where /proc/self/status cannot be read the umask is read with os.umask (and restored)."""
    import builtins

    import ni4c_learn.io as nio

    real_open = builtins.open

    def no_proc(file, *args, **kwargs):
        if str(file).startswith("/proc/"):
            raise OSError("no /proc here")
        return real_open(file, *args, **kwargs)

    umask(0o027)
    monkeypatch.setattr(builtins, "open", no_proc)
    assert nio.current_umask() == 0o027
    atomic_write_text(tmp_path / "t.txt", "x")
    monkeypatch.undo()
    assert stat.S_IMODE((tmp_path / "t.txt").stat().st_mode) == 0o640
    assert nio.current_umask() == 0o027
