"""Atomic writes never leave a half-written file; JSON conversion of numpy values."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ni4c_learn.io import atomic_write_bytes, atomic_write_json, to_jsonable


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
