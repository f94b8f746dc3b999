"""The generated results (README and docs/results.md): claims and time note from hand-made
tables with known verdicts, and the committed pages rebuilt byte for byte from the committed
tables."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from benchmarks import paper_report
from benchmarks.cells import env_tag
from benchmarks.suite_def import PAPER_PLANTS


def _stat(v):
    return {"mean": v, "std": 0.0, "n": 1}


def _write_plant(folder, env_id, kw, methods):
    summary = {m: {"seeds": [0], "seeds_ok": [0], **{k: _stat(v) for k, v in vals.items()}}
               for m, vals in methods.items()}
    path = folder / env_tag(env_id, kw) / "results.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({"summary": summary, "cells": []}))


def _claims(folder):
    return {c[0].split(":")[0]: c for c in paper_report._claims([folder])}


def test_beyond_training_and_cart_drift_claims_follow_the_numbers(tmp_path):
    for env_id, kw in PAPER_PLANTS:
        cart = env_id.startswith("CartPole")
        _write_plant(tmp_path, env_id, kw, {
            # the paper's method: the pole held (0.8) while the cart drifts (0.3 full state)
            "ni4c-paper": {"roa_fraction": 0.3 if cart else 0.7, "roa_outside_train": 0.6,
                           "roa_pole_only": 0.8},
            # ours: everything converges except outside the box on the cart-pole
            "ni4c": {"roa_fraction": 0.9, "roa_outside_train": 0.2 if cart else 0.9,
                     "roa_pole_only": 0.9}})
    claims = _claims(tmp_path)
    beyond = claims["ROA beyond the training region"]
    assert beyond[1].startswith("6/6 plants") and beyond[3] == "holds"
    assert beyond[2] == "5/6 plants (min 0.200)"
    drift = claims["Cart-pole"]
    assert drift[1] == "pole-only 0.800, full 0.300" and drift[3] == "holds"
    # the cart converging with the pole (pole-only = full state) does not show a drifting cart
    (tmp_path / env_tag("CartPole-NI4C-v0", {}) / "results.json").unlink()
    (tmp_path / env_tag("CartPole-NI4C-v0", {})).rmdir()
    _write_plant(tmp_path, "CartPole-NI4C-v0", {}, {
        "ni4c-paper": {"roa_fraction": 0.8, "roa_outside_train": 0.1, "roa_pole_only": 0.8}})
    claims = _claims(tmp_path)
    assert claims["Cart-pole"][3] == "does not hold"
    assert claims["ROA beyond the training region"][1] == "5/6 plants (min 0.100)"
    # with plants missing, every plant that has data holding is no verdict on "every plant"
    for env_id, kw in PAPER_PLANTS[1:]:
        (tmp_path / env_tag(env_id, kw) / "results.json").unlink()
    assert _claims(tmp_path)["ROA beyond the training region"][1:] == (
        "1/1 plants (min 0.600)", "1/1 plants (min 0.900)",
        "no verdict: not every plant is in the record")


def test_sample_efficiency_claim_needs_both_the_roa_and_fewer_samples(tmp_path):
    folder = tmp_path / "studies" / "sample_efficiency"
    folder.mkdir(parents=True)

    def write(rows):
        folder.joinpath("table.json").write_text(json.dumps({"rows": rows}))

    def row(plant, method, roa, samples):
        return {"plant": plant, "method": method, "roa": roa, "plant_samples": samples,
                "status": "ok"}

    rows = [row("A", "ni4c-paper", 0.5, 1_500), row("A", "ni4c-paper", 0.9, 45_000),
            row("A", "ppo", 0.91, 600_000), row("B", "ni4c-paper", 0.7, 45_000),
            row("B", "ppo", 0.6, 50_000)]
    write(rows)
    se = _claims(tmp_path)["Sample efficiency"]
    assert se[3] == "holds"
    assert "A: 0.900 (45000 samples) vs PPO 0.910 (600000)" in se[1]
    assert se[2] == "–"  # no rows of the default learner
    write(rows + [row("B", "ppo", 0.8, 100_000)])  # PPO's best on B now beyond reach
    assert _claims(tmp_path)["Sample efficiency"][3] == "does not hold"
    # the cheapest comparable point decides: 0.9 at 1,500 samples holds against PPO's 0.91
    write([row("A", "ni4c-paper", 0.9, 1_500), row("A", "ni4c-paper", 0.91, 45_000),
           row("A", "ppo", 0.91, 30_000)])
    se = _claims(tmp_path)["Sample efficiency"]
    assert se[3] == "holds" and se[1] == "A: 0.900 (1500 samples) vs PPO 0.910 (30000)"
    write([row("A", "ni4c-paper", 0.9, None), row("A", "ppo", 0.91, 30_000)])
    assert _claims(tmp_path)["Sample efficiency"][3] == "not run"  # no count: no verdict


def test_time_note_sums_the_cells_and_studies(tmp_path):
    cells = tmp_path / "plant" / "cells"
    cells.mkdir(parents=True)
    for name, method, secs in [("a", "ni4c", 1800.0), ("b", "ni4c", 1800.0), ("c", "ppo", 7200.0)]:
        (cells / f"{name}.json").write_text(json.dumps(
            {"status": "ok", "method": method, "cell_seconds": secs}))
    (cells / "d.json").write_text(json.dumps({"status": "error", "method": "ppo",
                                              "cell_seconds": 1e6}))
    study = tmp_path / "studies" / "alpha" / "plant" / "cells"
    study.mkdir(parents=True)
    (study / "x.json").write_text(json.dumps({"status": "ok", "cell_seconds": 3600.0}))
    (study / "y.json").write_text(json.dumps({"status": "error", "cell_seconds": 1e6}))
    # a study a later run skipped keeps its time in its config.json; the index only says so
    (tmp_path / "studies" / "index.json").write_text(json.dumps(
        {"studies": {"mc_dropout": "skipped (finished)", "tracking": "error: boom"}}))
    (tmp_path / "studies" / "mc_dropout").mkdir()
    (tmp_path / "studies" / "mc_dropout" / "config.json").write_text(json.dumps(
        {"study": "mc_dropout", "study_seconds": 3600.0}))
    note = paper_report.suite_time_note(tmp_path)
    assert "ni4c 1.0 h, ppo 2.0 h" in note
    assert "study cells 1.0 h; the studies' own runs 1.0 h; total 5.0 h" in note
    assert "about 2.5 h with `--jobs 2`" in note


def test_key_figures_are_inline_where_they_exist(tmp_path):
    root = tmp_path
    folder = root / "results"
    _write_plant(folder, "CartPole-NI4C-v0", {}, {"ni4c": {"roa_fraction": 0.5}})
    (folder / env_tag("CartPole-NI4C-v0", {}) / "roa_maps.png").write_bytes(b"png")
    study = folder / "studies" / "algorithm2"
    study.mkdir(parents=True)
    (study / "table.json").write_text(json.dumps({"rows": []}))
    (study / "figure.png").write_bytes(b"png")
    text = paper_report.results_section([folder], root)
    assert "![ROA maps, CartPole-NI4C-v0](results/CartPole-NI4C-v0/roa_maps.png)" in text
    assert "![study: algorithm2](results/studies/algorithm2/figure.png)" in text
    assert "ROA maps, NLinkPendulum-v0" not in text  # no table, no figure: nothing inline


def test_alpha_claim_compares_settling_spreads_and_says_when_it_cannot(tmp_path):
    folder = tmp_path / "studies" / "alpha"
    folder.mkdir(parents=True)

    def write(cart_settling):
        rows = [{"plant": plant, "alpha": a, "settling_s": t}
                for plant, times in (("NLinkPendulum-v0 (n=2)", (1.0, 2.0, 3.0)),
                                     ("CartPole-NI4C-v0", cart_settling),
                                     ("VehiclePath-v0", (2.0, 2.1, 2.2)))
                for a, t in zip((0.5, 1.0, 2.0), times, strict=True)]
        folder.joinpath("table.json").write_text(json.dumps({"rows": rows}))

    write((1.5, 2.0, 4.0))
    claim = _claims(tmp_path)["α changes the pendulums' responses much more than the vehicle's "
                              "(settling-time spread over α, 2-link / cart-pole vs vehicle, s)"]
    assert claim[1] == "2.00 / 2.50 vs 0.20" and claim[3] == "holds"
    write((1.5, None, 4.0))  # the cart-pole's response never settled at one α of three
    claim = next(c for c in paper_report._claims([tmp_path]) if c[0].startswith("α"))
    assert claim[3] == "no verdict: a response did not settle (or is missing) at some α"


def test_seeds_column_counts_the_seeds_asked_for_not_only_the_cells_on_disk(tmp_path):
    env_id, kw = PAPER_PLANTS[0]
    path = tmp_path / env_tag(env_id, kw) / "results.json"
    path.parent.mkdir(parents=True)
    roa = {"mean": 0.9, "std": 0.0, "n": 2}
    path.write_text(json.dumps({"summary": {
        "ppo": {"seeds": [0, 1], "seeds_ok": [0, 1], "roa_fraction": roa},
        "lqr": {"seeds": [0, 1, 2], "seeds_ok": [0, 2], "roa_fraction": roa}}, "cells": [],
        "config": {"seeds": [0, 1, 2]}}))
    rows = {line.split("|")[2].strip(): line.split("|")[3].strip()
            for line in paper_report.results_section([tmp_path], tmp_path).splitlines()
            if line.startswith(f"| {paper_report._label(env_id, kw)} |")}
    assert rows == {"ni4c-paper": "–", "ni4c": "–", "lqr": "2/3", "ppo": "2/3"}


ROOT = Path(__file__).resolve().parents[1]
PAGES = ("README.md", "docs/results.md")


def test_committed_pages_are_what_the_committed_tables_generate(tmp_path):
    """``python -m benchmarks.paper_report`` on the committed tables writes the committed README
    and docs/results.md again, byte for byte (regenerated into a copy, then compared)."""
    for page in PAGES:
        (tmp_path / page).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(ROOT / page, tmp_path / page)
    results = [str(ROOT / f) for f in paper_report.DEFAULT_RESULTS]
    argv = ["--root", str(ROOT), "--readme", str(tmp_path / "README.md")]
    assert paper_report.main(argv + [a for f in results for a in ("--results", f)]) == 0
    for page in PAGES:
        assert (tmp_path / page).read_bytes() == (ROOT / page).read_bytes(), (
            f"{page} is not what the committed tables give: run python -m benchmarks.paper_report")
    readme = (ROOT / "README.md").read_text()
    assert "<!-- paper-headline -->\n| plant | NI4C (`ni4c`)" in readme
    doc = (ROOT / "docs" / "results.md").read_text()
    assert "<!-- paper-results -->\n| plant | method | seeds ok |" in doc
    assert "<!-- paper-reproduce -->\n| paper claim |" in doc
    assert "](../benchmarks/results/paper/" in doc  # links relative to docs/


def test_each_file_gets_the_sections_whose_markers_it_holds(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("a\n<!-- paper-headline -->\nold\n<!-- /paper-headline -->\nb\n")
    assert paper_report.update_file(page, {"headline": "new", "results": "x"}) == ["headline"]
    assert page.read_text() == "a\n<!-- paper-headline -->\nnew\n<!-- /paper-headline -->\nb\n"
    page.write_text("no markers\n")
    with pytest.raises(ValueError, match="holds none"):
        paper_report.update_file(page, {"headline": "new"})
    page.write_text("<!-- paper-results -->\n")
    with pytest.raises(ValueError, match="without"):
        paper_report.update_file(page, {"results": "new"})


def test_headline_bolds_the_best_and_says_what_is_missing(tmp_path):
    env_id, kw = PAPER_PLANTS[0]
    _write_plant(tmp_path, env_id, kw, {"ni4c": {"roa_fraction": 0.9, "plant_samples": 30_014},
                                        "lqr": {"roa_fraction": 0.8,
                                                "plant_samples": 13_659_058}})
    rows = paper_report.headline_section([tmp_path]).splitlines()
    row = next(r for r in rows if r.startswith(f"| {paper_report._label(env_id, kw)} |"))
    assert row.endswith("| **0.900** | not run | 0.800 | not run | 30K / 13.7M / – |")
