"""How much of each plant's ROA box any recorded controller brings home: a reachability reading.

Every head-to-head cell of a bench folder (``<plant>/cells/<method>_seed<k>.npz``) holds the
success of its controller on the plant's shared starts. A start that *some* controller brings
home is controllable with the plant's input bound, so the union of all cells' successes is a
measured lower bound on the controllable fraction of the ROA box, and a target above it asks for
more than any method recorded has shown possible. Swept cells (``method@field=value``) are left
out. Cells of one plant that were not judged on the same starts are an error.

Writes ``benchmarks/results/union_bound.json`` (atomic)::

    python -m benchmarks.experiments.union_bound [--record benchmarks/results/paper] [--out FILE]
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parents[1] / "results"
CELL = re.compile(r"^(?P<method>[^@]+)_seed(?P<seed>\d+)\.npz$")


def cell_successes(cells: Path) -> tuple[np.ndarray, dict[str, dict[int, np.ndarray]]]:
    """The shared starts of one plant's cell folder and every head-to-head cell's per-start
    success, ``{method: {seed: (N,) bool}}``. Raises ValueError if its cells were judged on
    other starts, or if it has none."""
    success: dict[str, dict[int, np.ndarray]] = {}
    starts = None
    for path in sorted(cells.glob("*.npz")):
        match = CELL.match(path.name)
        if match is None:
            continue
        with np.load(path, allow_pickle=False) as z:
            if "success" not in z.files or "x0" not in z.files:
                continue
            ok, x0 = z["success"].astype(bool), z["x0"]
        if starts is None:
            starts = x0
        elif x0.shape != starts.shape or not np.array_equal(x0, starts):
            raise ValueError(f"{path} was judged on other starts than the other cells of {cells}")
        success.setdefault(match["method"], {})[int(match["seed"])] = ok
    if starts is None:
        raise ValueError(f"no head-to-head cells with per-start success in {cells}")
    return starts, success


def plant_union(cells: Path) -> dict:
    """``{"n_starts", "union", "methods": {method: {"seeds", "mean", "union"}}, "best_cell"}``
    of one plant's cell folder (`cell_successes`)."""
    starts, success = cell_successes(cells)
    every = np.zeros(len(starts), dtype=bool)
    methods, best = {}, ("", -1.0)
    for method, seeds in sorted(success.items()):
        mine = np.zeros(len(starts), dtype=bool)
        for seed, ok in sorted(seeds.items()):
            mine |= ok
            if ok.mean() > best[1]:
                best = (f"{method}_seed{seed}", float(ok.mean()))
        every |= mine
        methods[method] = {"seeds": sorted(seeds), "union": float(mine.mean()),
                           "mean": float(np.mean([ok.mean() for ok in seeds.values()]))}
    return {"n_starts": int(len(starts)), "union": float(every.mean()), "methods": methods,
            "best_cell": {"cell": best[0], "roa": best[1]}}


def main(argv: list[str] | None = None) -> dict:
    from ni4c_learn.io import atomic_write_json

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--record", default=str(RESULTS / "paper"), help="a bench --out folder")
    p.add_argument("--out", default=str(RESULTS / "union_bound.json"))
    args = p.parse_args(argv)
    record = Path(args.record)
    plants = {d.name: plant_union(d / "cells") for d in sorted(record.iterdir())
              if (d / "cells").is_dir()}
    if not plants:
        p.error(f"no <plant>/cells folders in {record}")
    for name, row in plants.items():
        per = ", ".join(f"{m} {v['mean']:.3f} (seeds together {v['union']:.3f})"
                        for m, v in row["methods"].items())
        print(f"{name}: union {row['union']:.4f} of {row['n_starts']} starts; {per}")
    result = {"record": str(record), "plants": plants}
    atomic_write_json(Path(args.out), result)
    return result


if __name__ == "__main__":
    main()
