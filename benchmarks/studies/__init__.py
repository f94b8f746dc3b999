"""The paper's studies, run by ``ni4c-bench --suite paper`` (`benchmarks.suite`).

Each study is a `benchmarks.studies.common.Study`: the bench cells it needs (run with the
head-to-head, resumable), its resolved settings (`benchmarks.suite_def`, per budget level) and a
``run`` that writes ``table.md``/``table.csv``/``table.json`` and ``figure.png`` under
``OUT/studies/<name>/``.

========================  ================================================================
``sample_efficiency``     ROA against plant samples, every method, 2-link and cart-pole
``random_weights``        Theorem-1 hypothesis with random weights against a plain MLP
``alpha``                 the paper's method with α at multiples of each plant's α
``depth``                 2 against 3 hidden layers (2-link and vehicle)
``algorithm2``            Algorithm 2 from a small safe region, round by round (2-link)
``mc_dropout``            MC-dropout failure probability over a 2-link slice
``tracking``              2-link tracking: reference against achieved angles
========================  ================================================================
"""

from __future__ import annotations

from benchmarks.studies.cell_studies import AlphaSweep, DepthAblation, SampleEfficiency
from benchmarks.studies.common import Study
from benchmarks.studies.portraits import RandomWeights, Tracking
from benchmarks.studies.safe_learning import Algorithm2, MCDropout

__all__ = ["all_studies", "Study"]


def all_studies() -> list[Study]:
    """One instance of every study, in `benchmarks.suite_def.STUDY_NAMES` order."""
    from benchmarks.suite_def import STUDY_NAMES

    by_name = {s.name: s for s in (SampleEfficiency(), RandomWeights(), AlphaSweep(),
                                   DepthAblation(), Algorithm2(), MCDropout(), Tracking())}
    return [by_name[n] for n in STUDY_NAMES]
