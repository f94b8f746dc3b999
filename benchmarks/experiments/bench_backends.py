"""Wall time of the same small `ni4c-bench` suite on ``--backend local`` and ``--backend ray``.

    python -m benchmarks.experiments.bench_backends [--jobs 2] [--seeds 0,1,2] \
        [--budget tiny|quick] [--repeats 2]

Each backend runs the suite ``--repeats`` times (interleaved: local, ray, ray, local, ...), each
run its own ``ni4c-bench`` process (fresh ``--out``, no figures) on this machine; ``--backend ray``
starts (and stops) its private local Ray instance of ``--jobs`` CPUs inside that process, so its
wall time includes Ray's start-up. The overhead per cell is ``(ray - local) / cells`` of the mean
wall times. All tables are compared (timing columns left out): same seeds, same numbers.
Results: ``benchmarks/results/backends.json``.
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from ni4c_learn.io import atomic_write_json

OUT = Path(__file__).resolve().parents[1] / "results" / "backends.json"
ROOT = Path(__file__).resolve().parents[2]
TIMING = {"fit_seconds", "eval_seconds"}


def _tables(out: Path) -> list[dict[str, str]]:
    rows: list[dict[str, str]] = []
    for path in sorted(out.glob("*/table.csv")):
        with open(path, newline="") as fh:
            rows += [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(fh)]
    return rows


def time_backend(backend: str, suite: list[str], out: Path) -> dict[str, Any]:
    """Run the suite on ``backend`` as one ``ni4c-bench`` process; its wall time and cells."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "benchmarks.bench", *suite, "--backend", backend,
                           "--out", str(out)], cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"--backend {backend} failed ({proc.returncode}):\n"
                           f"{proc.stderr[-3000:]}")
    rows = _tables(out)
    return {"wall_seconds": wall, "cells": len(rows),
            "cells_ok": sum(r["status"] == "ok" for r in rows), "rows": rows}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", action="append", default=None,
                    help="env ids (repeatable; default VehiclePath-v0 and CartPole-NI4C-v0)")
    ap.add_argument("--method", default="lqr,ni4c")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--budget", choices=("tiny", "quick"), default="tiny")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2,
                    help="runs per backend, interleaved local, ray, ray, local, ... (default 2)")
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)
    envs = args.env or ["VehiclePath-v0", "CartPole-NI4C-v0"]
    suite = [a for e in envs for a in ("--env", e)]
    suite += ["--method", args.method, "--seeds", args.seeds, "--budget", args.budget,
              "--jobs", str(args.jobs), "--no-figures"]
    load_before = os.getloadavg()
    order = [("local", "ray"), ("ray", "local")]  # ABBA...: drift of a shared machine cancels
    runs: dict[str, list[dict[str, Any]]] = {"local": [], "ray": []}
    with tempfile.TemporaryDirectory(prefix="ni4c-bench-backends-") as tmp:
        for i in range(args.repeats):
            for backend in order[i % 2]:
                runs[backend].append(time_backend(backend, suite, Path(tmp) / f"{backend}{i}"))
                print(f"{backend}: {runs[backend][-1]['wall_seconds']:.1f} s", flush=True)
    all_rows = [r.pop("rows") for b in ("local", "ray") for r in runs[b]]
    identical = all(rows == all_rows[0] for rows in all_rows)
    cells = runs["local"][0]["cells"]
    local, ray = ({"wall_seconds": sum(r["wall_seconds"] for r in runs[b]) / len(runs[b]),
                   "wall_seconds_runs": [r["wall_seconds"] for r in runs[b]],
                   "cells_ok": runs[b][0]["cells_ok"]} for b in ("local", "ray"))
    try:
        from importlib import metadata

        ray_version = metadata.version("ray")
    except Exception:  # noqa: BLE001
        ray_version = None
    result = {
        "command": ["ni4c-bench", *suite, "--backend", "local|ray"],
        "cells": cells,
        "local": local,
        "ray": ray,
        "overhead_seconds": ray["wall_seconds"] - local["wall_seconds"],
        "overhead_per_cell_seconds": (ray["wall_seconds"] - local["wall_seconds"]) / cells,
        "identical_tables": identical,
        "machine": {"python": platform.python_version(), "platform": platform.platform(),
                    "cpus": os.cpu_count(), "ray": ray_version,
                    "load_average_before": list(load_before),
                    "load_average_after": list(os.getloadavg())},
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "note": "wall_seconds: mean over the runs of a backend, each its own ni4c-bench process "
                "(order local, ray, ray, local, ...); ray's wall time includes "
                "starting and stopping its local Ray instance; the machine is shared, see the "
                "load averages",
    }
    atomic_write_json(Path(args.out), result, sort_keys=False)
    print(f"{cells} cells: local {local['wall_seconds']:.1f} s, ray {ray['wall_seconds']:.1f} s, "
          f"overhead {result['overhead_per_cell_seconds']:+.2f} s/cell; identical tables: "
          f"{identical}")
    return result


if __name__ == "__main__":
    main()
