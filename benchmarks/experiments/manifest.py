"""The manifest of a bench record's model and array files: what a rebuild is checked against.

A committed record (``ni4c-bench --out DIR``) keeps its tables, figures and JSON cell records;
the saved models (``<plant>/cells/<method>_seed<k>_model/``), the arrays
(``<plant>/cells/<method>_seed<k>.npz``) and the TensorBoard logs (``tb/``) are not committed.
``DIR/manifest.json`` lists, per cell, its JSON record, its ``cell_key`` and the sha256 and size
of each of its model and array files (paths relative to ``DIR``), and the other model and array
files of the record (a study's own working files). TensorBoard logs are not listed: they hold
wall-clock times and host names, so no rebuild matches them byte for byte.

    python -m benchmarks.experiments.manifest --record benchmarks/results/paper [--check]

Without ``--check`` the manifest is (re)written from the files on disk; a file that is absent
keeps its entry in the manifest already there. With ``--check`` every listed file found
on disk is compared with its hash (exit status 1 on a mismatch; absent files are counted).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ni4c_learn.io import atomic_write_text

__all__ = ["build", "check", "heavy", "manifest_text", "main", "MANIFEST"]

MANIFEST = "manifest.json"
HEAVY_SUFFIXES = (".pt", ".pth", ".npz", ".npy", ".pkl", ".zip", ".ckpt", ".onnx", ".h5")


def heavy(path: Path) -> bool:
    """Whether ``path`` is a model or array file (not a table, figure or JSON record)."""
    return path.suffix in HEAVY_SUFFIXES


def _tensorboard(rel: Path) -> bool:
    return "tb" in rel.parts or rel.name.startswith("events.out.tfevents")


def _entry(path: Path, root: Path) -> tuple[str, dict[str, Any]]:
    data = path.read_bytes()
    return path.relative_to(root).as_posix(), {"sha256": hashlib.sha256(data).hexdigest(),
                                               "bytes": len(data)}


def _cell_files(cell_json: Path) -> list[Path]:
    """A cell's arrays and every file of its saved model (those on disk)."""
    files = [cell_json.with_suffix(".npz")]
    model_dir = cell_json.with_name(f"{cell_json.stem}_model")
    if model_dir.is_dir():
        files += sorted(p for p in model_dir.rglob("*") if p.is_file())
    return [p for p in files if p.is_file()]


def build(record: Path, earlier: dict[str, Any] | None = None) -> dict[str, Any]:
    """The manifest of ``record`` from its files on disk; a file listed in ``earlier`` (a
    manifest written before the files were removed) and absent now keeps its entry."""
    record = Path(record)
    before = {c["cell"]: c for c in (earlier or {}).get("cells", [])}
    cells, claimed = [], set()
    for cell_json in sorted(record.rglob("cells/*.json")):
        rel = cell_json.relative_to(record)
        if _tensorboard(rel):
            continue
        try:
            rec = json.loads(cell_json.read_text())
        except (OSError, ValueError):
            continue
        files = _cell_files(cell_json)
        claimed.update(files)
        listed = dict(before.get(rel.as_posix(), {}).get("files", {}))
        listed.update(_entry(p, record) for p in files)
        cells.append({
            "cell": rel.as_posix(), "cell_key": rec.get("cell_key"), "method": rec.get("method"),
            "seed": rec.get("seed"), "status": rec.get("status"), "files": listed,
        })
    other = dict((earlier or {}).get("other_files", {}))
    for p in sorted(record.rglob("*")):
        rel = p.relative_to(record)
        if p.is_file() and p not in claimed and not _tensorboard(rel) and (
                heavy(p) or any(part.endswith("_model") or part == "model"
                                for part in rel.parts[:-1])):
            other.update([_entry(p, record)])
    return {"about": "sha256 of the model and array files of this record, which are not "
                     "committed; check a rebuild with python -m benchmarks.experiments.manifest "
                     "--record <this folder> --check",
            "cells": cells, "other_files": dict(sorted(other.items()))}


def manifest_text(manifest: dict[str, Any]) -> str:
    """The manifest as JSON text: one line per cell and per other file."""
    def line(v: Any) -> str:
        return json.dumps(v, ensure_ascii=False)

    cells = ",\n".join(f"    {line(c)}" for c in manifest["cells"])
    other = ",\n".join(f"    {line(k)}: {line(v)}" for k, v in manifest["other_files"].items())
    return (f'{{\n  "about": {line(manifest["about"])},\n  "cells": [\n{cells}\n  ],\n'
            f'  "other_files": {{\n{other}\n  }}\n}}\n')


def check(record: Path, manifest: dict[str, Any]) -> tuple[int, int, list[str]]:
    """``(matched, absent, mismatched paths)`` of the files ``manifest`` lists under ``record``."""
    listed = {k: v for c in manifest.get("cells", []) for k, v in c.get("files", {}).items()}
    listed.update(manifest.get("other_files", {}))
    matched, absent, bad = 0, 0, []
    for rel, want in sorted(listed.items()):
        path = Path(record) / rel
        if not path.is_file():
            absent += 1
        elif _entry(path, Path(record))[1]["sha256"] == want["sha256"]:
            matched += 1
        else:
            bad.append(rel)
    return matched, absent, bad


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--record", default="benchmarks/results/paper", help="a bench output folder")
    p.add_argument("--check", action="store_true",
                   help="compare the files on disk with the manifest instead of writing it")
    args = p.parse_args(argv)
    record = Path(args.record)
    path = record / MANIFEST
    earlier = json.loads(path.read_text()) if path.is_file() else None
    if args.check:
        if earlier is None:
            print(f"no {path}", file=sys.stderr)
            return 2
        matched, absent, bad = check(record, earlier)
        print(f"{matched} file(s) match, {absent} absent, {len(bad)} differ")
        for rel in bad:
            print(f"  differs: {rel}")
        return 1 if bad else 0
    manifest = build(record, earlier)
    atomic_write_text(path, manifest_text(manifest))
    n = sum(len(c["files"]) for c in manifest["cells"]) + len(manifest["other_files"])
    print(f"wrote {path}: {len(manifest['cells'])} cells, {n} files")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
