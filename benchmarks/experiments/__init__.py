"""One-off studies and performance measurements, run by hand with ``python -m``.

Each module answers one question and writes one record under ``benchmarks/results/`` (the
training, ROA and dynamics timings, the backends' speed, the hyper-parameter searches, the
union bound and the vehicle limit, the cart-pole and unseen-plant studies, ...). They may use
the `ni4c-bench` harness (`benchmarks.bench` and the modules it imports); the harness imports
nothing from here.
"""
