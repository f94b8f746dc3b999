"""A grid search over named configurations, on Ray Tune or one after the other in this process.

Shared by `benchmarks.experiments.ppo_search` (PPO hyper-parameters) and
`benchmarks.experiments.ni4c_search` (NI4C presets). A search declares its space as the
configuration names (``tune.grid_search``); every
trial calls ``trial(name, **static)`` — a module-level function, so Ray workers import it by
reference — which returns a JSON-able record with the held-out ROA fraction at
``record["roa"]["fraction"]`` (the metric, ``mode="max"``). Records come back to this process,
which alone hands them to ``on_record`` (the searches append them to their JSON file), so a
search's results file is the same whichever backend ran it.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from typing import Any

from ni4c_learn.io import to_jsonable

__all__ = ["search", "run_local", "run_tune", "tune_trial"]

Record = dict[str, Any]


def _timed(trial: Callable[..., Record], name: str, static: dict[str, Any]) -> Record:
    t0 = time.perf_counter()
    rec = trial(name, **static)
    rec["wall_seconds"] = time.perf_counter() - t0
    return rec


def run_local(trial: Callable[..., Record], names: Sequence[str], static: dict[str, Any],
              on_record: Callable[[Record], None]) -> int:
    """Run every configuration here, one after the other; returns the number of failures (0)."""
    for name in names:
        on_record(_timed(trial, name, static))
    return 0


def tune_trial(params: dict[str, Any], *, trial: Callable[..., Record], static: dict[str, Any],
               paths: list[str] | None = None) -> None:
    """One Tune trial: ``trial(params["config"], **static)``, reported as the metric ``roa`` and
    the whole record (``record``, JSON text) to the driver."""
    from ray import tune

    from benchmarks.ray_backend import worker_setup

    worker_setup(paths or [])
    rec = _timed(trial, params["config"], static)
    tune.report({"roa": float(rec["roa"]["fraction"]), "record": json.dumps(to_jsonable(rec))})


def run_tune(trial: Callable[..., Record], names: Sequence[str], static: dict[str, Any],
             on_record: Callable[[Record], None], *, name: str, jobs: int,
             address: str | None = None) -> int:
    """The grid on Ray Tune (``jobs`` trials at a time, one CPU each; a private local Ray
    instance, or the cluster at ``address``); returns the number of failed trials."""
    from benchmarks.ray_backend import import_ray

    ray = import_ray()
    from ray import tune

    from benchmarks.experiments import tune_search as mod  # by reference even when run as __main__

    class Recorder(tune.Callback):
        def on_trial_result(self, iteration, trials, trial, result, **info):  # noqa: D102
            if "record" in result:
                on_record(json.loads(result["record"]))

    started = not ray.is_initialized()
    if started:
        kwargs: dict[str, Any] = {"log_to_driver": False, "logging_level": "warning"}
        if address:
            kwargs["address"] = address
        else:
            kwargs.update(num_cpus=jobs, include_dashboard=False)
        ray.init(**kwargs)
    storage = tempfile.mkdtemp(prefix=f"ni4c-{name}-tune-")
    try:
        trainable = tune.with_resources(tune.with_parameters(
            mod.tune_trial, trial=trial, static=static, paths=[p for p in sys.path if p]),
            {"cpu": 1})
        tuner = tune.Tuner(
            trainable, param_space={"config": tune.grid_search(list(names))},
            tune_config=tune.TuneConfig(metric="roa", mode="max", max_concurrent_trials=jobs),
            run_config=tune.RunConfig(name=name, storage_path=storage, verbose=0,
                                      callbacks=[Recorder()],
                                      failure_config=tune.FailureConfig(max_failures=0)),
        )
        results = tuner.fit()
        failed = [r for r in results if r.error is not None]
        for r in failed:
            print(f"{(r.config or {}).get('config')}: FAILED {r.error}", flush=True)
        if len(failed) < len(results):
            best = results.get_best_result()
            print(f"best: {best.config['config']} (ROA {best.metrics['roa']:.3f})", flush=True)
        return len(failed)
    finally:
        shutil.rmtree(storage, ignore_errors=True)
        if started:
            ray.shutdown()


def search(trial: Callable[..., Record], names: Sequence[str], static: dict[str, Any],
           on_record: Callable[[Record], None], *, backend: str, name: str, jobs: int = 1,
           address: str | None = None) -> int:
    """`run_tune` (``backend="ray"``) or `run_local`; returns the exit status (1 if a trial
    failed)."""
    if backend == "ray":
        failed = run_tune(trial, names, static, on_record, name=name, jobs=jobs, address=address)
        return 1 if failed else 0
    return run_local(trial, names, static, on_record)
