"""The shared judge: what the learner, the baselines and the bench all measure controllers with.

`ni4c_learn.judge.rollout` (the one closed-loop loop), `ni4c_learn.judge.roa` (the ROA estimator
and its rule), `ni4c_learn.judge.certify` (certified sublevel sets), `ni4c_learn.judge.linearize`
(the one finite-difference linearisation and the one Riccati solver), `ni4c_learn.judge.methods`
(the `Method` protocol and the registry of methods). Nothing here imports a learner or a
baseline: they import this.
"""
