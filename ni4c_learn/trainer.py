"""The NI4C learner: Algorithm 1 (two-stage training), Algorithm 2 (iterative), MC dropout.

Only ``env.unwrapped.system`` facts (dims, boxes, bounds, x_eq, u_eq, Q, alpha, dt, error and angle
indices) and black-box queries (``env.unwrapped.f``, `ZeroInputQuery.f0`, ``env.step``) are used.

Stage 1 fits ĝ (eq. 7) on ``f(x, u) − f(x, 0)`` in per-row normalised units. Stage 2 fits NN_P and
π (eq. 11) on the error rows, ``f(x, 0) + ĝ(x, π(x)) − f_s(x)``, with ĝ frozen.

Hurwitz fix (all options of `NI4CConfig`; Theorem 1 is untouched because only the data, the loss
weights and a fixed diagonal factor inside P's ``AᵀA + B − Bᵀ`` form change):

* ``weighting="lyapunov"``: residual² · (1 + c)/(V/mean V + c), so *relative* errors near x_eq
  count (a plain MSE gives them almost no weight);
* ``near_eq_fraction`` / ``near_eq_shape="lyapunov"``: part of the data from the V-balanced box
  around x_eq, where coordinates with tiny Q weights (3-link velocities, cart position) dominate V;
* ``p_precondition="balanced"``: ``P = D(ÃᵀÃ + B̃ − B̃ᵀ)D`` so order-1 network outputs reach the
  order-1/Q entries P needs for those coordinates.

Measured with ``python -m benchmarks.bench_ni4c_fix`` (2000 samples, 20 epochs): the 3-link
closed loop goes from unstable to Hurwitz (ROA 0.00 → 0.68 for seed 0), 2-link and vehicle stay
Hurwitz. The cart-pole stays non-Hurwitz (see `tests/test_ni4c_envs.py` for why).

Training speed (`benchmarks.bench_training`, issue 3): batch-32 steps on a CPU are bound by
per-op overhead, so the default path (no dropout) skips autograd: `stage1_step` / `stage2_step`
compute each loss and its gradients with explicit tensor ops in TorchScript, NN_P and π run as
one batched MLP, and one fused Adam call updates a flat parameter buffer (`LeanAdam`
``flat=True``). Dropout falls back to autograd on `stage1_loss` / `stage2_loss`.
"""

from __future__ import annotations

import io
import json
import math
import os
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ni4c_learn.config import NI4CConfig
from ni4c_learn.data import Dataset, collect, sample_states
from ni4c_learn.io import atomic_write_bytes, atomic_write_json, to_jsonable
from ni4c_learn.nets import BoundedPolicy, ErrorMap, InputEffectNet, PNet, StableHypothesis

__all__ = [
    "NI4C",
    "NI4CModel",
    "TrainingDivergedError",
    "simulate_closed_loop",
    "simple_roa",
    "failure_probability",
    "closed_loop_jacobian",
]

MODEL_FILE = "model.pt"
CONFIG_FILE = "config.json"
FORMAT_VERSION = 1


class TrainingDivergedError(RuntimeError):
    """A training loss became NaN or infinite (the message names the stage and epoch)."""


# ---------------------------------------------------------------------------------- model
class NI4CModel(nn.Module):
    """The three NI4C networks plus all normalisation constants (buffers).

    Parameters
    ----------
    system : ControlSystem
        Plant description (facts only).
    cfg : NI4CConfig
    scales : dict of arrays, optional
        ``g_scale`` (nx,), ``res_scale`` (ne,), ``v_mean`` () from the data; unit defaults.
    """

    def __init__(self, system, cfg: NI4CConfig, scales: dict[str, Any] | None = None):
        super().__init__()
        nx, nu = system.state_dim, system.action_dim
        ne = len(system.error_indices)
        box = system.region(cfg.region)
        center = 0.5 * (box[0] + box[1])
        half = 0.5 * (box[1] - box[0])
        half = np.where(half > 0, half, 1.0)
        self.emap = ErrorMap(system.x_eq, center, half, system.error_indices, system.angle_indices)
        uc = 0.5 * (system.u_low + system.u_high)
        us = 0.5 * (system.u_high - system.u_low)
        scales = scales or {}
        g_scale = scales.get("g_scale", np.ones(nx))
        kw = dict(hidden=cfg.hidden, depth=cfg.depth, dropout=cfg.dropout)
        self.g = InputEffectNet(self.emap, nx, nu, uc, us, g_scale, **kw)
        Q = system.Q if cfg.Q is None else np.asarray(cfg.Q, dtype=np.float64)
        if Q.ndim == 1:
            Q = np.diag(Q)
        if Q.shape != (ne, ne) or not np.allclose(Q, Q.T) or np.linalg.eigvalsh(Q).min() <= 0:
            raise ValueError(f"Q must be a symmetric positive-definite ({ne}, {ne}) matrix")
        d = None
        if cfg.p_precondition == "balanced":
            # D_i = sqrt(s_i / (2 Q_ii h_i)): −P∇V of order s_i (the row's spread) for e_i ~ h_i
            s_res = np.asarray(scales.get("res_scale", np.ones(ne)), dtype=np.float64)
            h_err = half[list(system.error_indices)]
            d = np.sqrt(s_res / (2.0 * np.diag(Q) * h_err))
        self.p = PNet(self.emap, nx, ne, cfg.p_rank, d=d, **kw)
        alpha = system.alpha if cfg.alpha is None else float(cfg.alpha)
        if not alpha > 0:
            raise ValueError(f"alpha must be > 0, got {alpha}")
        self.fs = StableHypothesis(self.p, Q, alpha, cfg.eps)
        self.pi = BoundedPolicy(self.emap, nx, nu, system.u_low, system.u_high, system.u_eq, **kw)
        self.register_buffer(
            "res_scale", torch.as_tensor(scales.get("res_scale", np.ones(ne)), dtype=torch.float32)
        )
        self.register_buffer("v_mean", torch.as_tensor(float(scales.get("v_mean", 1.0))))
        self.register_buffer("d_mean", torch.as_tensor(float(scales.get("d_mean", 1.0))))

    def weight_distance(self, x: torch.Tensor, kind: str) -> torch.Tensor:
        """Distance-to-x_eq measure of the loss weighting, normalised to mean 1 over the data:
        ``V(x)/mean V`` ("lyapunov") or ``‖e/h‖²/mean`` with h the box half-widths ("distance")."""
        e = self.emap.error(x)
        if kind == "lyapunov":
            return self.fs.lyapunov(e) / self.v_mean
        h = self.emap.x_scale.index_select(-1, self.emap.err_idx)
        return ((e / h) ** 2).sum(-1) / self.d_mean

    def closed_loop_residual(self, x: torch.Tensor, f0e: torch.Tensor) -> torch.Tensor:
        """Eq. 11 residual ``f(x,0) + ĝ(x, π(x)) − f_s(x)`` on error rows, divided by res_scale."""
        u = self.pi(x)
        g = self.g(x, u).index_select(-1, self.emap.err_idx)
        return (f0e + g - self.fs(x)) / self.res_scale


def _row_scale(*arrays: np.ndarray, floor: float) -> np.ndarray:
    s = np.max(np.stack([a.std(axis=0) for a in arrays]), axis=0)
    top = s.max() if s.size and np.isfinite(s).all() and s.max() > 0 else 1.0
    return np.maximum(s, floor * top)


def compute_scales(system, data: Dataset, cfg: NI4CConfig) -> dict[str, Any]:
    """Per-row output scales and the mean V of the data (see `NI4CConfig.scale_floor`)."""
    g = data.fu - data.f0
    err = list(system.error_indices)
    g_scale = _row_scale(g, floor=cfg.scale_floor)
    if cfg.normalise_residual:
        res_scale = _row_scale(data.f0[:, err], g[:, err], floor=cfg.scale_floor)
    else:
        res_scale = np.ones(len(err))
    Q = system.Q if cfg.Q is None else np.asarray(cfg.Q, dtype=np.float64)
    if np.ndim(Q) == 1:
        Q = np.diag(Q)
    e = system.error(data.x)
    v_mean = float(np.einsum("bi,ij,bj->b", e, Q, e).mean())
    box = system.region(cfg.region)
    half = 0.5 * (box[1] - box[0])
    half = np.where(half > 0, half, 1.0)[err]
    d_mean = float(((e / half) ** 2).sum(axis=1).mean())
    return {
        "g_scale": g_scale,
        "res_scale": res_scale,
        "v_mean": max(v_mean, 1e-12),
        "d_mean": max(d_mean, 1e-12),
    }


# ---------------------------------------------------------------------------------- simulation
def _env_system(env):
    base = getattr(env, "unwrapped", env)
    if not hasattr(base, "system") or not hasattr(base, "f"):
        raise ValueError(
            "env must be an ni4c ControlEnv (env.unwrapped.system and env.unwrapped.f)"
        )
    return base, base.system


def simulate_closed_loop(
    env,
    policy: Callable[[np.ndarray], np.ndarray],
    x0: np.ndarray,
    horizon: float = 20.0,
    v_threshold: float = 1e-3,
) -> dict[str, np.ndarray]:
    """Simulate ``x' = f(x, π(x))`` from ``x0`` through the black-box ``env.unwrapped.f``.

    RK4 with the input held over each ``dt`` (as the env steps), angles wrapped, the input clipped
    to the bound. NI4C's rule (paper sec. IV-A): a start fails as soon as the state leaves X; it
    succeeds if the running average ``V̄ ← 0.9 V̄ + 0.1 V`` (started at 100) ends ≤ ``v_threshold``.

    Returns
    -------
    dict
        ``success`` (N,) bool, ``left`` (N,) bool, ``vbar`` (N,), ``x_final`` (N, nx).
    """
    base, system = _env_system(env)
    x = np.array(x0, dtype=np.float64, ndmin=2)
    n = len(x)
    alive = np.ones(n, dtype=bool)
    vbar = np.full(n, 100.0)
    dt = system.dt
    ai = list(system.angle_indices)
    for _ in range(int(round(horizon / dt))):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        xa = x[idx]
        u = system.clip_action(np.asarray(policy(xa), dtype=np.float64).reshape(len(idx), -1))
        with np.errstate(all="ignore"):
            k1 = base.f(xa, u)
            k2 = base.f(xa + 0.5 * dt * k1, u) if np.isfinite(k1).all() else k1
            k3 = base.f(xa + 0.5 * dt * k2, u) if np.isfinite(k2).all() else k2
            k4 = base.f(xa + dt * k3, u) if np.isfinite(k3).all() else k3
            xn = xa + dt / 6.0 * (k1 + 2 * (k2 + k3) + k4)
        if ai:
            xn[:, ai] = (xn[:, ai] + np.pi) % (2 * np.pi) - np.pi
        ok = system.in_bounds(xn)
        x[idx] = xn
        alive[idx[~ok]] = False
        vbar[idx[ok]] = 0.9 * vbar[idx[ok]] + 0.1 * system.lyapunov(xn[ok])
    success = alive & (vbar <= v_threshold)
    return {"success": success, "left": ~alive, "vbar": vbar, "x_final": x}


class SimpleROA:
    """Result of `simple_roa` (subset of the shared estimator's result: fraction, success, x0)."""

    def __init__(self, x0: np.ndarray, success: np.ndarray):
        self.x0, self.success = x0, success
        self.fraction = float(success.mean()) if len(success) else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"fraction": self.fraction, "n": int(len(self.success))}


def simple_roa(
    env, policy, n: int = 1000, seed: int = 0, horizon: float = 20.0, region: str = "roa", **_: Any
) -> SimpleROA:
    """A minimal ROA estimate: ``n`` uniform starts in ``region``, NI4C's rule (see
    `simulate_closed_loop`). The shared estimator is `ni4c_learn.roa.estimate_roa`."""
    _, system = _env_system(env)
    x0 = system.sample(np.random.default_rng(seed), int(n), region)
    return SimpleROA(x0, simulate_closed_loop(env, policy, x0, horizon)["success"])


def _default_roa_fn():
    try:
        from ni4c_learn.roa import estimate_roa
    except ImportError:  # pragma: no cover - roa.py is written in parallel
        warnings.warn(
            "ni4c_learn.roa not available; using ni4c_learn.trainer.simple_roa", stacklevel=3
        )
        return simple_roa
    return estimate_roa


def closed_loop_jacobian(env, policy, x: np.ndarray | None = None, h: float = 1e-3) -> np.ndarray:
    """Central finite-difference Jacobian of the *true* closed loop ``x ↦ f(x, π(x))`` at ``x``
    (default x_eq), over the error coordinates' rows and columns (exogenous coordinates held).

    ``h = 1e-3``: a float32 policy resolves inputs to ~1e-7, so ``h = 1e-5`` puts ~0.1 of
    rounding noise on the gains (enough to flip the sign of a small eigenvalue)."""
    base, system = _env_system(env)
    x = system.x_eq.copy() if x is None else np.asarray(x, dtype=np.float64)
    err = list(system.error_indices)
    cols = []
    for i in err:
        d = np.zeros(system.state_dim)
        d[i] = h
        xp, xm = (x + d)[None], (x - d)[None]
        fp = base.f(xp, system.clip_action(policy(xp)))[0]
        fm = base.f(xm, system.clip_action(policy(xm)))[0]
        cols.append((fp - fm)[err] / (2 * h))
    return np.stack(cols, axis=1)


# ---------------------------------------------------------------------------------- training
class LeanAdam:
    """Adam (torch's fused CPU kernel) without `torch.optim.Optimizer`'s per-step Python work.

    Same update as ``torch.optim.Adam(params, lr, betas, eps, weight_decay, fused=True)`` (a test
    checks bit-equality); the state lists are built once and all parameters share one step
    counter, so a batch-32 step saves ~130 µs of bookkeeping. Falls back to
    ``torch.optim.Adam(foreach=True)`` where the fused kernel is missing. ``param_groups``
    mirrors the torch API for setting ``lr``.

    With ``flat=True`` the parameters' storage is moved into one contiguous buffer (each
    parameter becomes a view of it, values unchanged) and their ``.grad`` into a second one that
    stays allocated; one fused kernel call then updates everything. The gradients must be
    written in place (as `stage1_step` / `stage2_step` do); `zero_grad` is then a no-op.
    """

    def __init__(self, params, lr=1e-3, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.0, flat=False):
        self.params = [p for p in params if p.requires_grad]
        self.param_groups = [{"lr": float(lr)}]
        self.betas, self.eps, self.weight_decay = betas, float(eps), float(weight_decay)
        self.flat = bool(flat)
        if self.flat:
            self._flatten()
        self._fused = hasattr(torch, "_fused_adam_")
        targets = [self._flat] if self.flat else self.params
        if self._fused:
            self.m = [torch.zeros_like(p) for p in targets]
            self.v = [torch.zeros_like(p) for p in targets]
            self._step = torch.zeros((), dtype=torch.float32)
            self.steps = [self._step] * len(targets)
        else:  # pragma: no cover - torch without the fused CPU kernel
            self._opt = torch.optim.Adam(
                targets, lr=lr, betas=betas, eps=eps, weight_decay=weight_decay, foreach=True
            )
            self.param_groups = self._opt.param_groups

    def _flatten(self) -> None:
        total = sum(p.numel() for p in self.params)
        dtype = self.params[0].dtype if self.params else torch.float32
        flat = torch.empty(total, dtype=dtype)
        grad = torch.zeros(total, dtype=dtype)
        off = 0
        with torch.no_grad():
            for p in self.params:
                if p.dtype != dtype:
                    raise ValueError(f"flat LeanAdam needs one dtype, got {dtype} and {p.dtype}")
                n = p.numel()
                flat[off : off + n].copy_(p.reshape(-1))
                p.data = flat[off : off + n].view_as(p)
                p.grad = grad[off : off + n].view_as(p)
                off += n
        self._flat = nn.Parameter(flat, requires_grad=False)
        self._flat.grad = grad

    def zero_grad(self, set_to_none: bool = True) -> None:
        if self.flat:
            return
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        if not self._fused:  # pragma: no cover
            self._opt.step()
            return
        if self.flat:
            params, grads = [self._flat], [self._flat.grad]
        else:
            params = self.params
            grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        self._step += 1
        torch._fused_adam_(
            params,
            grads,
            self.m,
            self.v,
            [],
            self.steps,
            lr=self.param_groups[0]["lr"],
            beta1=self.betas[0],
            beta2=self.betas[1],
            weight_decay=self.weight_decay,
            eps=self.eps,
            amsgrad=False,
            maximize=False,
            grad_scale=None,
            found_inf=None,
        )


def _denormals_flushed() -> bool:
    """Whether this thread currently flushes subnormal float32 values to zero."""
    return bool(torch.tensor(1e-40, dtype=torch.float32).mul(1.0).item() == 0.0)


class _Stage:
    """One training stage with pre-built tensors and index batching (no DataLoader)."""

    def __init__(
        self,
        name,
        params,
        loss_fn,
        train,
        val,
        cfg,
        epochs,
        gen,
        writer,
        ckpt,
        module,
        curves,
        progress,
        trained,
        step_fn=None,
    ):
        self.trained = trained
        self.step_fn = step_fn
        self.step_offset = len(curves.get("stage1/val_loss", [])) if name == "stage2" else 0
        self.name, self.params, self.loss_fn = name, list(params), loss_fn
        self.train, self.val, self.cfg, self.epochs = train, val, cfg, epochs
        self.gen, self.writer, self.ckpt, self.module = gen, writer, ckpt, module
        self.curves, self.progress = curves, progress

    def run(self) -> float:
        cfg = self.cfg
        # manual gradients (no autograd graph) unless dropout needs the generic path
        manual = self.step_fn is not None and cfg.dropout == 0.0
        opt = LeanAdam(
            self.params,
            lr=cfg.lr,
            weight_decay=cfg.weight_decay if self.name == "stage1" else 0.0,
            flat=manual,
        )
        step_fn = self.step_fn(self.module, cfg.torchscript) if manual else None
        n = self.train[0].shape[0]
        bs = min(cfg.batch_size, n)
        train = step_fn.prepare(self.train, bs) if manual else self.train
        best, best_state = math.inf, None
        from tqdm.auto import tqdm

        bar = tqdm(
            range(self.epochs),
            desc=f"NI4C {self.name}",
            disable=self.progress,
            leave=False,
            dynamic_ncols=True,
        )
        tr_curve = self.curves.setdefault(f"{self.name}/train_loss", [])
        va_curve = self.curves.setdefault(f"{self.name}/val_loss", [])
        for epoch in bar:
            lr = max(cfg.lr * cfg.lr_decay**epoch, cfg.lr_min) if cfg.lr_min < cfg.lr else cfg.lr
            for group in opt.param_groups:
                group["lr"] = lr
            for mod in self.trained:
                mod.train()
            perm = torch.randperm(n, generator=self.gen)
            tensors = [t[perm] for t in train]
            total = torch.zeros(())
            n_batches = 0
            for k in range(0, n - bs + 1, bs):
                batch = [t[k : k + bs] for t in tensors]
                if step_fn is not None:
                    loss = step_fn(*batch)
                else:
                    loss = self.loss_fn(*batch)
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    loss = loss.detach()
                opt.step()
                total += loss
                n_batches += 1
            train_loss = float(total) / max(n_batches, 1)
            self.module.eval()
            with torch.inference_mode():
                val_loss = float(self.loss_fn(*self.val))
            if not (math.isfinite(train_loss) and math.isfinite(val_loss)):
                if best_state is not None:
                    self._restore(best_state)
                where = f" (best checkpoint kept in {self.ckpt})" if self.ckpt else ""
                raise TrainingDivergedError(
                    f"NI4C {self.name}: loss became non-finite at epoch {epoch + 1}/{self.epochs} "
                    f"(train {train_loss}, val {val_loss}); best weights restored{where}"
                )
            tr_curve.append(train_loss)
            va_curve.append(val_loss)
            if self.writer is not None:
                step = len(va_curve) - 1
                self.writer.add_scalar(f"{self.name}/train_loss", train_loss, step)
                self.writer.add_scalar(f"{self.name}/val_loss", val_loss, step)
                self.writer.add_scalar("lr", lr, self.step_offset + step)
            if val_loss < best:
                best = val_loss
                best_state = [p.detach().clone() for p in self.params]
                if self.ckpt is not None:
                    self._save_ckpt()
            bar.set_postfix(train=f"{train_loss:.3g}", val=f"{val_loss:.3g}", refresh=False)
        bar.close()
        if best_state is not None:
            self._restore(best_state)
        return best

    def _restore(self, state) -> None:
        with torch.no_grad():
            for p, s in zip(self.params, state, strict=True):
                p.copy_(s)

    def _save_ckpt(self) -> None:
        buf = io.BytesIO()
        torch.save({k: v.detach().clone() for k, v in self.module.state_dict().items()}, buf)
        atomic_write_bytes(Path(self.ckpt) / f"{self.name}_best.pt", buf.getvalue())


class NI4C:
    """Neural Identification for Control (Saha & Mukhopadhyay), on any ni4c ``ControlEnv``.

    Parameters
    ----------
    env : gymnasium.Env
        The black-box plant (``env.unwrapped.system`` facts and ``env.unwrapped.f`` queries).
    seed : int
        Seeds data sampling, weight initialisation and batching (same seed, same numbers on CPU).
    **overrides
        Any `NI4CConfig` field (``Q``, ``alpha``, ``hidden``, ``dropout``, ``weighting``, ...).

    Attributes
    ----------
    samples_used : int
        Black-box ``f`` queries (or env steps with ``data="transitions"``) spent learning.
    learning_curves : dict[str, list[float]]
        ``stage1/train_loss``, ``stage1/val_loss``, ``stage2/train_loss``, ``stage2/val_loss``.
    fit_seconds : float
        Wall time of the last `fit` / `fit_iterative`, data collection included.

    Examples
    --------
    >>> import gymnasium as gym, ni4c_envs
    >>> from ni4c_learn import NI4C
    >>> env = gym.make("NLinkPendulum-v0", n=2)
    >>> agent = NI4C(env, seed=0)
    >>> agent.fit(n_train=10_000, n_val=5_000, epochs=300)  # doctest: +SKIP
    >>> u = agent.policy(env.unwrapped.system.x_eq[None])  # doctest: +SKIP
    """

    def __init__(self, env, seed: int = 0, **overrides: Any):
        _, self.system = _env_system(env)
        self.env = env
        self.seed = int(seed)
        unknown = set(overrides) - NI4CConfig.field_names()
        if unknown:
            raise ValueError(
                f"unknown NI4C options {sorted(unknown)}; "
                f"expected fields of NI4CConfig: {sorted(NI4CConfig.field_names())}"
            )
        if "Q" in overrides and overrides["Q"] is not None:
            overrides["Q"] = np.asarray(overrides["Q"], dtype=np.float64).tolist()
        self.config = NI4CConfig(**overrides)
        self.samples_used = 0
        self.learning_curves: dict[str, list[float]] = {}
        self.fit_seconds = 0.0
        self.dataset: Dataset | None = None
        self.val_dataset: Dataset | None = None
        self.history: list[dict[str, Any]] = []
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            self.model = NI4CModel(self.system, self.config)
        self.model.eval()

    # ------------------------------------------------------------------ data
    def collect_data(self, n: int, seed: int, **kw: Any) -> Dataset:
        """Collect ``n`` samples with this agent's config (source, region, near-x_eq fraction)."""
        cfg = self.config
        spec = getattr(getattr(self.env, "unwrapped", self.env), "spec", None)
        meta = {
            "env_id": getattr(spec, "id", None) if spec else None,
            "env_kwargs": dict(getattr(spec, "kwargs", {}) or {}) if spec else {},
            "system": self.system.name,
        }
        kw.setdefault("region", cfg.region)
        kw.setdefault("near_eq_fraction", cfg.near_eq_fraction)
        kw.setdefault("near_eq_scale", cfg.near_eq_scale)
        kw.setdefault("near_eq_shape", cfg.near_eq_shape)
        kw.setdefault("Q", cfg.Q)
        data = collect(
            self.env,
            n,
            seed=seed,
            source=cfg.data,
            obs_noise=cfg.obs_noise,
            meta=to_jsonable(meta),
            **kw,
        )
        self.samples_used += int(data.meta.get("queries", 0)) + int(data.meta.get("env_steps", 0))
        return data

    # ------------------------------------------------------------------ Algorithm 1
    def fit(
        self,
        n_train: int = 10_000,
        n_val: int = 5_000,
        epochs: int | None = None,
        batch_size: int | None = None,
        lr: float | None = None,
        lr_decay: float | None = None,
        dataset: Dataset | None = None,
        val_dataset: Dataset | None = None,
        skip_stage1: bool = False,
        **overrides: Any,
    ) -> NI4C:
        """Algorithm 1: collect data, train ĝ (stage 1, eq. 7), then NN_P and π (stage 2, eq. 11).

        Parameters
        ----------
        n_train, n_val : int
            Training / validation samples (paper: 10K / 5K). Ignored for a given ``dataset``.
        epochs, batch_size, lr, lr_decay : optional
            Override the config (paper: 300, 32, 1e-3, 0.99).
        dataset, val_dataset : Dataset, optional
            Use these instead of collecting (``samples_used`` is then not increased).
        skip_stage1 : bool
            Keep the current ĝ (resume after stage 1).
        **overrides
            Other `NI4CConfig` fields (``tensorboard``, ``checkpoint_dir``, ``progress``, ...).

        Returns
        -------
        NI4C
            ``self``.
        """
        t0 = time.perf_counter()
        for key, val in (
            ("epochs", epochs),
            ("batch_size", batch_size),
            ("lr", lr),
            ("lr_decay", lr_decay),
        ):
            if val is not None:
                overrides[key] = val
        self._update_config(overrides)
        if dataset is None:
            if int(n_train) < 1 or int(n_val) < 1:
                raise ValueError(f"n_train and n_val must be >= 1, got {n_train}, {n_val}")
            ss = np.random.SeedSequence(self.seed).spawn(2)
            dataset = self.collect_data(int(n_train), int(ss[0].generate_state(1)[0]))
            val_dataset = self.collect_data(int(n_val), int(ss[1].generate_state(1)[0]))
        elif val_dataset is None:
            raise ValueError("pass val_dataset together with dataset")
        self.dataset, self.val_dataset = dataset, val_dataset
        self._train(dataset, val_dataset, skip_stage1=skip_stage1)
        self.fit_seconds = time.perf_counter() - t0
        return self

    def _update_config(self, overrides: dict[str, Any]) -> None:
        if not overrides:
            return
        unknown = set(overrides) - NI4CConfig.field_names()
        if unknown:
            raise ValueError(f"unknown NI4C options {sorted(unknown)}")
        structural = {
            "hidden",
            "depth",
            "p_rank",
            "dropout",
            "eps",
            "Q",
            "alpha",
            "region",
            "p_precondition",
        }
        changed = {
            k for k in overrides if k in structural and overrides[k] != getattr(self.config, k)
        }
        if changed:
            raise ValueError(f"{sorted(changed)} fix the network structure; pass them to NI4C(...)")
        self.config = NI4CConfig.from_dict({**self.config.to_dict(), **overrides})

    def _train(self, data: Dataset, val: Dataset, skip_stage1: bool = False) -> None:
        cfg = self.config
        threads_before = torch.get_num_threads()
        if cfg.threads:
            torch.set_num_threads(int(cfg.threads))
        # subnormal floats (Adam's moments of rarely-used weights decay into them) make the
        # kernels touching them several times slower (the stage-1 Adam call: ~45 → ~13 µs);
        # flush them to zero while training
        flushed_before = _denormals_flushed()
        torch.set_flush_denormal(True)
        writer = None
        if cfg.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(cfg.tensorboard)
        try:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(self.seed + 1)
                gen = torch.Generator().manual_seed(self.seed + 2)
                if not skip_stage1:
                    scales = compute_scales(self.system, data, cfg)
                    self.model = NI4CModel(self.system, cfg, scales)
                m = self.model
                t = _tensors(data, m)
                v = _tensors(val, m)
                if not skip_stage1:
                    self._stage1(t, v, gen, writer)
                self._stage2(t, v, gen, writer)
                if writer is not None:
                    hp = {
                        k: (v if isinstance(v, (int, float, str, bool)) else str(v))
                        for k, v in cfg.to_dict().items()
                        if k != "extra"
                    }
                    final = {
                        f"hparam/{k}": min(c)
                        for k, c in self.learning_curves.items()
                        if k.endswith("val_loss") and c
                    }
                    writer.add_hparams(hp, final, run_name="hparams")
        finally:
            if writer is not None:
                writer.close()
            if cfg.threads:
                torch.set_num_threads(threads_before)
            torch.set_flush_denormal(flushed_before)
        self.model.eval()

    def _stage1(self, t, v, gen, writer) -> float:
        g = self.model.g
        for p in g.parameters():
            p.requires_grad_(True)
        stage = _Stage(
            "stage1",
            g.parameters(),
            stage1_loss(self.model),
            stage1_tensors(self.model, t),
            stage1_tensors(self.model, v),
            self.config,
            self.config.epochs,
            gen,
            writer,
            self.config.checkpoint_dir,
            self.model,
            self.learning_curves,
            None if self.config.progress is None else not self.config.progress,
            [g],
            stage1_step,
        )
        return stage.run()

    def _stage2(self, t, v, gen, writer) -> float:
        m, cfg = self.model, self.config
        m.g.eval()  # frozen ĝ: no dropout in stage 2
        for p in m.g.parameters():
            p.requires_grad_(False)
        params = list(m.p.parameters()) + list(m.pi.parameters())
        paired = pair_order(m.p.mlp, m.pi.m)
        if len(paired) == len(params) and {id(q) for q in paired} == {id(q) for q in params}:
            params = paired  # flat layout with the hidden layers side by side (`_PairMLP`)
        epochs = cfg.epochs_stage2 or cfg.epochs
        stage = _Stage(
            "stage2",
            params,
            stage2_loss(m),
            stage2_tensors(m, t, cfg),
            stage2_tensors(m, v, cfg),
            cfg,
            epochs,
            gen,
            writer,
            cfg.checkpoint_dir,
            m,
            self.learning_curves,
            None if cfg.progress is None else not cfg.progress,
            [m.p, m.pi],
            stage2_step,
        )
        try:
            return stage.run()
        finally:
            for p in m.g.parameters():
                p.requires_grad_(True)

    # ------------------------------------------------------------------ Algorithm 2
    def fit_iterative(
        self,
        rounds: int = 3,
        n_per_round: int = 5_000,
        n_val: int = 2_000,
        epochs: int = 100,
        initial_scale: float = 0.3,
        explore: float = 0.3,
        roa_fn: Callable | None = None,
        roa_n: int = 1_000,
        roa_horizon: float = 10.0,
        roa_kwargs: dict | None = None,
        **overrides: Any,
    ) -> list[dict[str, Any]]:
        """Algorithm 2 (paper sec. IV-C): grow the data from a small safe region along the ROA.

        Round 1 trains on ``n_per_round`` samples from the sampling box shrunk around x_eq by
        ``initial_scale``. After each round the ROA of the current π is estimated with
        ``roa_fn(env, policy, n=roa_n, seed=..., horizon=roa_horizon, **roa_kwargs)`` (default:
        `ni4c_learn.roa.estimate_roa`; any callable returning an object with ``fraction``,
        ``success`` (N,) and ``x0`` (N, nx) works). The next round samples ``n_per_round`` new
        states around the successful starts (jittered by 5% of the sampling box), applies
        ``π(x)`` plus uniform exploration of ``explore`` × the half-range, clipped to the bound,
        adds these samples to the data and retrains both stages.

        Returns
        -------
        list of dict
            Per round: ``round``, ``roa_fraction``, ``n_samples``, ``samples_used`` (data queries
            plus the plant steps the ROA simulations took, ``roa_steps``), ``roa`` (the
            estimator's ``to_dict()`` where it has one).
        """
        t0 = time.perf_counter()
        if int(rounds) < 1:
            raise ValueError(f"rounds must be >= 1, got {rounds}")
        if not 0 < initial_scale <= 1:
            raise ValueError(f"initial_scale must be in (0, 1], got {initial_scale}")
        overrides["epochs"] = epochs
        self._update_config(overrides)
        roa_fn = roa_fn or _default_roa_fn()
        sys_ = self.system
        rng = np.random.default_rng(self.seed + 1000)
        box = sys_.region(self.config.region)
        half = 0.5 * (box[1] - box[0])
        x_tr = sample_states(sys_, rng, int(n_per_round), self.config.region, 1.0, initial_scale)
        x_va = sample_states(sys_, rng, int(n_val), self.config.region, 1.0, initial_scale)
        data = self.collect_data(len(x_tr), int(rng.integers(2**31)), x=x_tr)
        val = self.collect_data(len(x_va), int(rng.integers(2**31)), x=x_va)
        self.history = []
        for r in range(int(rounds)):
            self._train(data, val)
            res = roa_fn(
                self.env,
                self.policy,
                n=int(roa_n),
                seed=self.seed + r,
                horizon=roa_horizon,
                **(roa_kwargs or {}),
            )
            # the ROA simulation runs the plant: count its steps as samples spent on learning
            full = int(round(roa_horizon / sys_.dt))
            stf = getattr(res, "steps_to_fail", None)
            if stf is not None:
                stf = np.asarray(stf)
                roa_steps = int(np.where(stf >= 0, stf, full).sum())
            else:
                roa_steps = int(len(np.asarray(res.success)) * full)
            self.samples_used += roa_steps
            rec = {
                "round": r + 1,
                "roa_steps": roa_steps,
                "roa_fraction": float(res.fraction),
                "n_samples": len(data),
                "samples_used": int(self.samples_used),
            }
            if hasattr(res, "to_dict"):
                rec["roa"] = to_jsonable(res.to_dict())
            self.history.append(rec)
            if r == int(rounds) - 1:
                break
            ok = np.asarray(res.x0)[np.asarray(res.success, dtype=bool)]
            if len(ok) == 0:
                warnings.warn(
                    "Algorithm 2: empty ROA estimate; sampling from the initial region",
                    stacklevel=2,
                )
                ok = sample_states(sys_, rng, 100, self.config.region, 1.0, initial_scale)
            pick = ok[rng.integers(len(ok), size=int(n_per_round))]
            x_new = pick + 0.05 * half * rng.uniform(-1, 1, size=pick.shape)
            x_new = np.clip(x_new, box[0], box[1])
            span = 0.5 * (sys_.u_high - sys_.u_low)
            u_new = self.policy(x_new) + explore * span * rng.uniform(
                -1, 1, size=(len(x_new), sys_.action_dim)
            )
            u_new = sys_.clip_action(u_new)
            new = self.collect_data(len(x_new), int(rng.integers(2**31)), x=x_new, u=u_new)
            data = _concat(data, new)
        self.dataset, self.val_dataset = data, val
        self.fit_seconds = time.perf_counter() - t0
        return self.history

    # ------------------------------------------------------------------ policy
    def _as_tensor(self, x: Any) -> tuple[np.ndarray, torch.Tensor, bool]:
        nx = self.system.state_dim
        arr = np.asarray(x, dtype=np.float64)
        single = arr.ndim == 1
        if single:
            arr = arr[None]
        if arr.ndim != 2 or arr.shape[1] != nx:
            raise ValueError(f"x must have shape ({nx},) or (B, {nx}), got {np.shape(x)}")
        if not np.isfinite(arr).all():
            raise ValueError("x contains NaN or inf")
        return arr, torch.as_tensor(arr, dtype=torch.float32), single

    def policy(self, x: Any) -> np.ndarray:
        """``π(x)`` in physical units: (B, nx) -> (B, nu) (or (nx,) -> (nu,)), inside the bound.

        Exactly ``u_eq`` at ``x_eq``.
        """
        arr, xt, single = self._as_tensor(x)
        self.model.eval()
        with torch.no_grad():
            u = self.model.pi(xt).double().numpy()
        u = self.system.clip_action(u)
        at_eq = (arr == self.system.x_eq).all(axis=1)
        u[at_eq] = self.system.u_eq
        return u[0] if single else u

    __call__ = policy

    def policy_samples(self, x: Any, n_mc: int = 50, seed: int | None = None) -> np.ndarray:
        """MC-dropout samples of π: (n_mc, B, nu); sample k uses one fixed dropout mask for the
        whole batch (a sampled policy). Needs ``dropout > 0``."""
        if self.config.dropout <= 0:
            raise ValueError(
                "policy_samples needs a model trained with dropout > 0 (NI4C(env, dropout=0.2))"
            )
        arr, xt, single = self._as_tensor(x)
        masks = self.sample_policy_masks(n_mc, seed)
        u = self._policy_with_masks(xt.unsqueeze(0).expand(int(n_mc), -1, -1), masks)
        return u[:, 0] if single else u

    def sample_policy_masks(self, n_mc: int, seed: int | None = None) -> list[torch.Tensor]:
        """``n_mc`` fixed dropout masks of the policy net (see `policy_samples`)."""
        if int(n_mc) < 1:
            raise ValueError(f"n_mc must be >= 1, got {n_mc}")
        gen = torch.Generator().manual_seed(self.seed + 7 if seed is None else int(seed))
        return self.model.pi.m.sample_masks(int(n_mc), gen)

    def _policy_with_masks(self, xt: torch.Tensor, masks) -> np.ndarray:
        with torch.no_grad():
            u = self.model.pi(xt, masks).double().numpy()
        return np.clip(u, self.system.u_low, self.system.u_high)

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike) -> Path:
        """Write ``path/model.pt`` (a state dict of tensors) and ``path/config.json``; atomic."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        torch.save({k: v.detach().clone() for k, v in self.model.state_dict().items()}, buf)
        atomic_write_bytes(path / MODEL_FILE, buf.getvalue())
        atomic_write_json(
            path / CONFIG_FILE,
            {
                "format_version": FORMAT_VERSION,
                "method": "ni4c",
                "seed": self.seed,
                "config": to_jsonable(self.config.to_dict()),
                "system": _system_signature(self.system),
                "samples_used": int(self.samples_used),
                "fit_seconds": float(self.fit_seconds),
                "learning_curves": self.learning_curves,
                "history": to_jsonable(self.history),
            },
        )
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, env) -> NI4C:
        """Load a model written by `save` for ``env``; corrupt/mismatched files: ValueError."""
        path = Path(path)
        cfg_path, model_path = path / CONFIG_FILE, path / MODEL_FILE
        if not cfg_path.exists() or not model_path.exists():
            raise FileNotFoundError(f"{path}: expected {CONFIG_FILE} and {MODEL_FILE}")
        try:
            meta = json.loads(cfg_path.read_text())
            cfg = meta["config"]
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise ValueError(f"{cfg_path}: corrupt NI4C config ({exc})") from exc
        if meta.get("method") != "ni4c" or meta.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{cfg_path}: not an NI4C model of format {FORMAT_VERSION}")
        _, system = _env_system(env)
        want, got = _system_signature(system), meta.get("system")
        if want != got:
            diff = sorted(k for k in want if not got or want[k] != got.get(k))
            raise ValueError(
                f"{path}: model was trained for a different system (differs in {diff})"
            )
        try:
            state = torch.load(model_path, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise ValueError(f"{model_path}: corrupt or unreadable weights ({exc})") from exc
        agent = cls(env, seed=int(meta.get("seed", 0)), **cfg)
        if not isinstance(state, dict) or not all(
            isinstance(v, torch.Tensor) for v in state.values()
        ):
            raise ValueError(f"{model_path}: expected a state dict of tensors")
        try:
            agent.model.load_state_dict(state, strict=True)
        except RuntimeError as exc:
            raise ValueError(f"{model_path}: weights do not match the config ({exc})") from exc
        agent.model.eval()
        agent.samples_used = int(meta.get("samples_used", 0))
        agent.fit_seconds = float(meta.get("fit_seconds", 0.0))
        agent.learning_curves = {k: list(v) for k, v in meta.get("learning_curves", {}).items()}
        agent.history = list(meta.get("history", []))
        return agent


def failure_probability(
    agent: NI4C,
    x0: np.ndarray,
    n_mc: int = 50,
    horizon: float = 20.0,
    seed: int | None = None,
    env=None,
    v_threshold: float = 1e-3,
) -> np.ndarray:
    """Per-start failure probability over ``n_mc`` MC-dropout closed-loop simulations.

    Each of the ``n_mc`` sampled policies (one fixed dropout mask each, see
    `NI4C.policy_samples`) is simulated from every start through the black-box plant with
    NI4C's rule (see `simulate_closed_loop`); the result is the fraction of failed runs per start.

    Returns
    -------
    numpy.ndarray, shape (N,)
    """
    base, system = _env_system(env if env is not None else agent.env)
    x0 = np.array(x0, dtype=np.float64, ndmin=2)
    n, k = len(x0), int(n_mc)
    masks = agent.sample_policy_masks(k, seed)
    x = np.tile(x0, (k, 1))  # sample j owns rows j*n:(j+1)*n
    alive = np.ones(k * n, dtype=bool)
    vbar = np.full(k * n, 100.0)
    dt, ai = system.dt, list(system.angle_indices)
    for _ in range(int(round(horizon / dt))):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        xt = torch.as_tensor(x.reshape(k, n, -1), dtype=torch.float32)
        u = agent._policy_with_masks(xt, masks).reshape(k * n, -1)[idx]
        xa = x[idx]
        with np.errstate(all="ignore"):
            k1 = base.f(xa, u)
            k2 = base.f(xa + 0.5 * dt * k1, u)
            k3 = base.f(xa + 0.5 * dt * k2, u)
            k4 = base.f(xa + dt * k3, u)
            xn = xa + dt / 6.0 * (k1 + 2 * (k2 + k3) + k4)
        if ai:
            xn[:, ai] = (xn[:, ai] + np.pi) % (2 * np.pi) - np.pi
        ok = system.in_bounds(xn)
        x[idx[ok]] = xn[ok]
        alive[idx[~ok]] = False
        vbar[idx[ok]] = 0.9 * vbar[idx[ok]] + 0.1 * system.lyapunov(xn[ok])
    success = alive & (vbar <= v_threshold)
    return (~success).reshape(k, n).mean(axis=0)


# ---------------------------------------------------------------------------------- helpers
# ---------------------------------------------------------------------------------- fast losses
# Training-time versions of the eq. 7 / eq. 11 losses on tensors precomputed once per stage:
# everything that does not depend on trainable weights (normalised inputs, error coordinates,
# ∇V, V, ‖∇V‖², loss weights, the frozen ĝ's h(x̃, 0̃) branch) is computed up front, so a step
# only runs what the gradient needs. `NI4CModel.closed_loop_residual` is the reference; a test
# checks both agree.


def stage1_tensors(m: NI4CModel, t: list[torch.Tensor]) -> list[torch.Tensor]:
    """[(N, 2, nx+nu) stacked inputs (x̃, ũ) and (x̃, 0̃), (N, nx) normalised targets]."""
    x, u, gn, _ = t
    g = m.g
    with torch.no_grad():
        xn = m.emap.normalise(x)
        un = (u - g.u_center) / g.u_scale
        u0 = (-g.u_center / g.u_scale).expand_as(un)
        inp = torch.stack([torch.cat([xn, un], -1), torch.cat([xn, u0], -1)], 1).contiguous()
    return [inp, gn]


def stage1_loss(m: NI4CModel) -> Callable[..., torch.Tensor]:
    """Eq. 7 in normalised output units: ``mean ‖(h(x̃,ũ) − h(x̃,0̃)) − (f(x,u) − f(x,0))/s‖²``."""
    h = m.g.h

    def loss(inp: torch.Tensor, gn: torch.Tensor) -> torch.Tensor:
        b, _, k = inp.shape
        out = h(inp.reshape(2 * b, k)).reshape(b, 2, -1)
        return ((out[:, 0] - out[:, 1] - gn) ** 2).sum(-1).mean()

    return loss


def stage2_tensors(m: NI4CModel, t: list[torch.Tensor], cfg: NI4CConfig) -> list[torch.Tensor]:
    """[x̃, ∇V, V, ‖∇V‖² (guarded), loss weight, f(x,0)_err / r, h(x̃, 0̃)_err] per sample."""
    x, u, _, f0e = t
    g, fs = m.g, m.fs
    err = m.emap.err_idx
    with torch.no_grad():
        xn = m.emap.normalise(x)
        e = m.emap.error(x)
        grad = 2.0 * e @ fs.Q
        v = (e * (e @ fs.Q)).sum(-1, keepdim=True)
        g2 = torch.maximum((grad * grad).sum(-1, keepdim=True), fs.g2_min)
        if cfg.weighting == "none":
            w = torch.ones(len(x))
        else:
            c = float(cfg.weight_c)
            w = (1.0 + c) / (m.weight_distance(x, cfg.weighting) + c)
        u0 = (-g.u_center / g.u_scale).expand(len(x), -1)
        was = g.h.training
        g.h.eval()
        h0 = g.h(torch.cat([xn, u0], -1)).index_select(-1, err)
        g.h.train(was)
        first = g.h.hidden[0]  # frozen: its state part is a constant per sample
        hx = xn @ first.weight[:, : xn.shape[1]].T + first.bias
    return [xn, grad, v, g2, w, f0e / m.res_scale, h0, hx]


def stage2_loss(m: NI4CModel) -> Callable[..., torch.Tensor]:
    """Eq. 11 (weighted, row-normalised): ``mean w ‖(f0 + ĝ(x, π(x)) − f_s(x)) / r‖²``."""
    pi, g, p, fs = m.pi, m.g, m.p, m.fs
    err = m.emap.err_idx
    xn_eq = m.emap.normalise(m.emap.x_eq).reshape(1, -1)
    g_fac = (g.out_scale.index_select(-1, err) / m.res_scale).detach()
    inv_r = (1.0 / m.res_scale).detach()
    ne, rank, alpha = p.ne, p.rank, fs.alpha
    d = p.d

    nx = xn_eq.shape[1]
    h_rest = list(g.h.hidden)[1:]
    w_out = g.h.out.weight.index_select(0, err).detach()
    b_out = g.h.out.bias.index_select(0, err).detach()

    def loss(xn, grad, v, g2, w, f0r, h0, hx):
        b = xn.shape[0]
        z_all = pi.m(torch.cat([xn, xn_eq], 0))
        z = z_all[:b] - z_all[b:]
        u = pi.u_eq + pi.span * (torch.sigmoid(z + pi.bias) - torch.sigmoid(pi.bias))
        un = (u - g.u_center) / g.u_scale
        # frozen ĝ: first layer = precomputed state part + input part, only the error rows out
        hid = torch.relu(torch.addmm(hx, un, g.h.hidden[0].weight[:, nx:].T))
        for layer in h_rest:
            hid = torch.relu(layer(hid))
        gerr = (torch.addmm(b_out, hid, w_out.T) - h0) * g_fac
        out = p.mlp(xn)
        a = out[:, : rank * ne].reshape(b, rank, ne)
        bb = out[:, rank * ne :].reshape(b, ne, ne)
        core = a.transpose(1, 2) @ a + bb - bb.transpose(1, 2)
        pg = d * (core @ (d * grad).unsqueeze(-1)).squeeze(-1)
        wv = (grad * pg).sum(-1, keepdim=True)
        f_s = -pg - torch.relu(alpha * v - wv) / g2 * grad
        r = f0r + gerr - f_s * inv_r
        return (w * (r * r).sum(-1)).mean()

    return loss


# ------------------------------------------------------------------------------ manual gradients
# Batch-32 steps are overhead-bound: autograd's graph and the per-node engine work cost more than
# the arithmetic. The two functions below compute the eq. 7 / eq. 11 losses *and* their gradients
# with explicit tensor ops (no autograd graph), writing the gradients into the parameters' ``.grad``
# buffers with ``out=``. They are used when no dropout is active (dropout masks need autograd's
# generic path); a test checks they match autograd on `stage1_loss` / `stage2_loss`.


_linear = torch.nn.functional.linear
# ReLU's backward as one kernel: ``grad`` where ``out > 0``, else 0 (``grad * (out > 0)`` costs
# a comparison, a dtype conversion and a multiply)
_threshold_backward = torch.ops.aten.threshold_backward.default


def _relu_back(grad: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    return _threshold_backward(grad, out, 0.0)


def _linears(mlp) -> list[nn.Linear]:
    return [*mlp.hidden, mlp.out]


def _mlp_forward(layers: list[nn.Linear], x: torch.Tensor) -> list[torch.Tensor]:
    """Activations ``[x, relu(z1), ..., relu(z_L), out]`` of a ReLU MLP (no dropout)."""
    acts = [x]
    for lin in layers[:-1]:
        x = torch.relu(_linear(x, lin.weight, lin.bias))
        acts.append(x)
    acts.append(_linear(x, layers[-1].weight, layers[-1].bias))
    return acts


def _mlp_backward(
    layers: list[nn.Linear], acts: list[torch.Tensor], dout: torch.Tensor, weights: bool = True
) -> torch.Tensor | None:
    """Back-propagate ``dout`` (gradient of the MLP's output) through ``layers``.

    With ``weights`` the parameter gradients are written into ``lin.weight.grad`` /
    ``lin.bias.grad`` (preallocated); returns the gradient of the input (None when not needed,
    i.e. when ``weights`` is set: the inputs are data)."""
    dz = dout
    for k in range(len(layers) - 1, -1, -1):
        lin = layers[k]
        h = acts[k]
        if weights:
            torch.mm(dz.t(), h, out=lin.weight.grad)
            torch.sum(dz, 0, out=lin.bias.grad)
            if k == 0:
                return None
        dh = dz @ lin.weight
        if k == 0:
            return dh
        dz = _relu_back(dh, h)
    return None  # pragma: no cover


# The arithmetic of the two manual steps, written so TorchScript can compile it (the same
# functions also run as plain Python; equal up to float rounding, a test checks both against
# autograd). Scripting removes Python's per-op dispatch (~10% of a batch-32 step); `_script`
# falls back to plain Python where TorchScript is unavailable.
def _stage1_core(
    inp: torch.Tensor,
    gn: torch.Tensor,
    ws: list[torch.Tensor],
    bs: list[torch.Tensor],
    gws: list[torch.Tensor],
    gbs: list[torch.Tensor],
) -> torch.Tensor:
    b = inp.shape[0]
    x = inp.reshape(2 * b, inp.shape[2])
    acts = [x]
    n_layers = len(ws)
    for i in range(n_layers - 1):
        x = torch.relu(torch.nn.functional.linear(x, ws[i], bs[i]))
        acts.append(x)
    out = torch.nn.functional.linear(x, ws[n_layers - 1], bs[n_layers - 1]).reshape(b, 2, -1)
    diff = out[:, 0] - out[:, 1] - gn
    loss = (diff * diff).sum(-1).mean()
    dd = diff.mul_(2.0 / b)
    dz = torch.stack([dd, -dd], 1).reshape(2 * b, -1)
    for k in range(n_layers - 1, -1, -1):
        h = acts[k]
        torch.mm(dz.t(), h, out=gws[k])
        torch.sum(dz, 0, out=gbs[k])
        if k > 0:
            dz = torch.ops.aten.threshold_backward(torch.mm(dz, ws[k]), h, 0.0)
    return loss


def _stage2_core(
    xn: torch.Tensor,
    dg: torch.Tensor,
    dg_t: torch.Tensor,
    gi: torch.Tensor,
    gi2: torch.Tensor,
    av: torch.Tensor,
    ig2: torch.Tensor,
    wb: torch.Tensor,
    c0: torch.Tensor,
    hx: torch.Tensor,
    consts: list[torch.Tensor],
    pw: list[torch.Tensor],
    pwt: list[torch.Tensor],
    pb: list[torch.Tensor],
    pgw: list[torch.Tensor],
    pgb: list[torch.Tensor],
    gw: list[torch.Tensor],
    gb: list[torch.Tensor],
    outs: list[torch.Tensor],
    dh: torch.Tensor,
    rank: int,
    ne: int,
) -> torch.Tensor:
    xn_eq, pib, w1s, w1s_t, w_out, b_out, w_out2, dinv, dinv2 = consts[:9]
    po_w, po_b, po_gw, po_gb, qo_w, qo_b, qo_gw, qo_gb = outs[:8]
    b = xn.shape[0]
    rn = rank * ne
    # NN_P (index 0) and π (index 1) as one batched MLP on [x̃; x̃_eq]
    h = torch.cat([xn, xn_eq], 0).unsqueeze(0).expand(2, -1, -1)
    acts = [h]
    for i in range(len(pw)):
        h = torch.relu(torch.baddbmm(pb[i], h, pwt[i]))
        acts.append(h)
    hp = h[0, :b]
    o = torch.nn.functional.linear(h[1], qo_w, qo_b)
    out = torch.nn.functional.linear(hp, po_w, po_b)
    s = torch.sigmoid(o[:b] - (o[b:] - pib))
    # frozen ĝ on the error rows (residual units)
    qa = [torch.relu(torch.addmm(hx, s, w1s))]
    for i in range(len(gw)):
        qa.append(torch.relu(torch.nn.functional.linear(qa[-1], gw[i], gb[i])))
    gerr = torch.nn.functional.linear(qa[-1], w_out, b_out)
    a = out[:, :rn].reshape(b, rank, ne)
    bb = out[:, rn:].reshape(b, ne, ne)
    sa = torch.bmm(a, dg)
    core = torch.baddbmm(torch.bmm(bb - bb.transpose(1, 2), dg), a.transpose(1, 2), sa)
    gap = torch.relu(av - (sa * sa).sum(1))
    r = torch.addcmul(torch.addcmul(c0, core.squeeze(-1), dinv), gap * ig2, gi).add_(gerr)
    tmp = r * wb
    loss = (tmp * r).sum()
    # backward
    dcore = (tmp * dinv2).unsqueeze(-1)
    dgap = torch.ops.aten.threshold_backward((tmp * gi2).sum(-1, keepdim=True).mul_(ig2), gap, 0.0)
    dskew = torch.bmm(dcore, dg_t)
    dbb = dskew - dskew.transpose(1, 2)
    dsa = torch.bmm(a, dcore).addcmul_(sa, dgap.unsqueeze(-1), value=-2.0)
    da = torch.baddbmm(torch.bmm(sa, dcore.transpose(1, 2)), dsa, dg_t)
    dout = torch.cat([da.reshape(b, rn), dbb.reshape(b, ne * ne)], 1)
    dq = torch.mm(tmp, w_out2)
    for k in range(len(gw) - 1, -1, -1):
        dq = torch.mm(torch.ops.aten.threshold_backward(dq, qa[k + 1], 0.0), gw[k])
    dz = torch.ops.aten.sigmoid_backward(
        torch.mm(torch.ops.aten.threshold_backward(dq, qa[0], 0.0), w1s_t), s
    )
    do = torch.cat([dz, dz.sum(0, keepdim=True).neg_()], 0)
    # both nets' backward
    torch.mm(dout.t(), hp, out=po_gw)
    torch.sum(dout, 0, out=po_gb)
    torch.mm(do.t(), h[1], out=qo_gw)
    torch.sum(do, 0, out=qo_gb)
    torch.mm(dout, po_w, out=dh[0, :b])
    torch.mm(do, qo_w, out=dh[1])
    dhk = dh
    for k in range(len(pw) - 1, -1, -1):
        dzk = torch.ops.aten.threshold_backward(dhk, acts[k + 1], 0.0)
        torch.bmm(dzk.transpose(1, 2), acts[k], out=pgw[k])
        torch.sum(dzk, 1, out=pgb[k])
        if k > 0:
            dhk = torch.bmm(dzk, pw[k])
    return loss


_SCRIPTED: dict[str, Callable] = {}


def _script(fn: Callable) -> Callable:
    """``torch.jit.script(fn)`` (cached), or ``fn`` itself where scripting is unavailable.

    Both cores are scripted together on first use: TorchScript reads the source from disk, so
    this keeps the window in which an edited file could be read small."""
    if not _SCRIPTED:
        for core in (_stage1_core, _stage2_core):
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    _SCRIPTED[core.__name__] = torch.jit.script(core)
            except Exception:  # pragma: no cover - torch without a working TorchScript
                _SCRIPTED[core.__name__] = core
    return _SCRIPTED.get(fn.__name__, fn)


def _stacked(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor | None:
    """A (2, *shape) view over ``a`` and ``b`` if ``b`` directly follows ``a`` in memory."""
    if a.shape != b.shape or not (a.is_contiguous() and b.is_contiguous()):
        return None
    if a.untyped_storage().data_ptr() != b.untyped_storage().data_ptr():
        return None
    if b.storage_offset() != a.storage_offset() + a.numel():
        return None
    return a.as_strided((2, *a.shape), (a.numel(), *a.stride()), a.storage_offset())


def pair_order(first: nn.Module, second: nn.Module) -> list[nn.Parameter]:
    """Parameters of two equally shaped MLPs, hidden layers interleaved (first's, then second's
    weight; then both biases; ...), output layers last: with `LeanAdam` ``flat=True`` the two
    nets' hidden layers then lie side by side and `stage2_step` runs them as one batched MLP."""
    order = []
    for la, lb in zip(first.hidden, second.hidden, strict=False):
        order += [la.weight, lb.weight, la.bias, lb.bias]
    order += [first.out.weight, first.out.bias, second.out.weight, second.out.bias]
    return order


class _PairMLP:
    """Two MLPs with equal hidden shapes whose hidden layers are stacked views (see `pair_order`):
    forward and backward as one batched (bmm) MLP on a shared input; None-like when the
    parameters are not laid out that way (``ok`` False)."""

    def __init__(self, first, second):
        self.first, self.second = first, second
        self.ok = len(first.hidden) == len(second.hidden)
        self.w, self.wt, self.b, self.gw, self.gb = [], [], [], [], []
        for la, lb in zip(first.hidden, second.hidden, strict=False):
            if not self.ok:
                break
            w = _stacked(la.weight.detach(), lb.weight.detach())
            bias = _stacked(la.bias.detach(), lb.bias.detach())
            grads = (la.weight.grad, lb.weight.grad, la.bias.grad, lb.bias.grad)
            if w is None or bias is None or any(g is None for g in grads):
                self.ok = False
                break
            gw, gb = _stacked(grads[0], grads[1]), _stacked(grads[2], grads[3])
            if gw is None or gb is None:
                self.ok = False
                break
            self.w.append(w)
            self.wt.append(w.transpose(1, 2))
            self.b.append(bias.unsqueeze(1))
            self.gw.append(gw)
            self.gb.append(gb)
        self._dh: dict[int, torch.Tensor] = {}

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Hidden activations ``[x (2, n, k) expanded, h1, ..., h_L]``, each (2, n, H)."""
        h = x.unsqueeze(0).expand(2, -1, -1)
        acts = [h]
        for w, bias in zip(self.wt, self.b, strict=True):
            h = torch.relu(torch.baddbmm(bias, h, w))
            acts.append(h)
        return acts

    def backward(self, acts, h_first: torch.Tensor, d_first, d_second) -> None:
        """Gradients of both nets given their output gradients; ``d_first`` covers the first
        ``len(d_first)`` rows of the first net (the rest of its rows do not count)."""
        hl = acts[-1]
        n, nf = hl.shape[1], d_first.shape[0]
        fo, so = self.first.out, self.second.out
        torch.mm(d_first.t(), h_first, out=fo.weight.grad)
        torch.sum(d_first, 0, out=fo.bias.grad)
        torch.mm(d_second.t(), hl[1], out=so.weight.grad)
        torch.sum(d_second, 0, out=so.bias.grad)
        dh = self._dh.get(n)
        if dh is None or dh.dtype != hl.dtype:
            dh = self._dh[n] = torch.zeros(2, n, hl.shape[2], dtype=hl.dtype)
        torch.mm(d_first, fo.weight, out=dh[0, :nf])
        torch.mm(d_second, so.weight, out=dh[1])
        for k in range(len(self.w) - 1, -1, -1):
            dz = _relu_back(dh, acts[k + 1])
            torch.bmm(dz.transpose(1, 2), acts[k], out=self.gw[k])
            torch.sum(dz, 1, out=self.gb[k])
            if k:
                dh = torch.bmm(dz, self.w[k])


def _grad_buffers(params) -> list[torch.Tensor]:
    """The ``.grad`` tensors of ``params`` (allocated as zeros where missing): the manual steps
    write into these very tensors."""
    out = []
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
        out.append(p.grad)
    return out


def stage1_step(m: NI4CModel, script: bool = True) -> Callable[..., torch.Tensor]:
    """Eq. 7 loss (as `stage1_loss`) and its gradients into ``m.g``'s ``.grad`` buffers.

    ``script``: run the TorchScript version of the arithmetic (`_stage1_core`), else Python."""
    layers = _linears(m.g.h)
    ws = [lin.weight.detach() for lin in layers]
    bs = [lin.bias.detach() for lin in layers]
    gws = _grad_buffers(lin.weight for lin in layers)
    gbs = _grad_buffers(lin.bias for lin in layers)
    core = _script(_stage1_core) if script else _stage1_core

    @torch.no_grad()
    def step(inp: torch.Tensor, gn: torch.Tensor) -> torch.Tensor:
        return core(inp, gn, ws, bs, gws, gbs)

    step.prepare = lambda tensors, batch_size: tensors
    return step


def stage2_step(m: NI4CModel, script: bool = True) -> Callable[..., torch.Tensor]:
    """Eq. 11 loss (as `stage2_loss`) and its gradients into NN_P's and π's ``.grad`` buffers.

    The returned ``step`` takes the per-sample tensors of ``step.prepare(stage2_tensors(...),
    batch_size)``: besides `stage2_tensors`' constants it folds everything that does not depend
    on trained weights (``D∇V``, ``αV``, ``1/‖∇V‖²``, ``f(x,0) − h(x̃,0̃)`` in residual units, the
    zero-input offset of ĝ's first layer, the batch mean's ``w/B``) so a step runs only what the
    gradient needs. Uses ``W = ∇Vᵀ P ∇V = ‖A D∇V‖²`` (the skew part of P cancels exactly), so
    the loss is the same function as `stage2_loss` up to float rounding. Where NN_P and π are
    laid out side by side (`pair_order` + flat `LeanAdam`) they run as one batched MLP, in
    TorchScript with ``script`` (`_stage2_core`)."""
    pi, g, p, fs = m.pi, m.g, m.p, m.fs
    err = m.emap.err_idx
    with torch.no_grad():
        xn_eq = m.emap.normalise(m.emap.x_eq).reshape(1, -1)
        g_fac = g.out_scale.index_select(-1, err) / m.res_scale
        inv_r = 1.0 / m.res_scale
        d = p.d.clone()
        dinv = d * inv_r  # r ∋ (d ⊙ core) / r_s
        # ĝ's normalised input un = ku ⊙ σ(z + b) + cu, folded into its first layer
        ku = pi.span / g.u_scale
        cu = (pi.u_eq - pi.span * torch.sigmoid(pi.bias) - g.u_center) / g.u_scale
        nx = xn_eq.shape[1]
        w1u_t = g.h.hidden[0].weight[:, nx:].t()
        w1s = (ku.unsqueeze(-1) * w1u_t).contiguous()  # s @ w1s == (un − cu) @ W1uᵀ
        w1s_t = w1s.t().contiguous()
        h_off = cu @ w1u_t  # (H,)
        g_rest = list(g.h.hidden)[1:]
        # output rows of ĝ on the error coordinates, in residual units
        w_out = (g.h.out.weight.index_select(0, err) * g_fac.unsqueeze(-1)).contiguous()
        b_out = g.h.out.bias.index_select(0, err) * g_fac
        w_out2 = 2.0 * w_out  # the loss' factor 2 folded into the backward constants
        dinv2 = 2.0 * dinv
        pib = pi.bias.clone()
    pi_layers, p_layers = _linears(pi.m), _linears(p.mlp)
    ne, rank, alpha = p.ne, p.rank, fs.alpha
    rn = rank * ne
    _grad_buffers([*p.mlp.parameters(), *pi.m.parameters()])
    pair = _PairMLP(p.mlp, pi.m)  # NN_P and π as one batched MLP where laid out for it
    p_out, pi_out = p.mlp.out, pi.m.out
    sig_back = torch.ops.aten.sigmoid_backward.default

    def prepare(tensors: list[torch.Tensor], batch_size: int) -> list[torch.Tensor]:
        xn, grad, v, g2, w, f0r, h0, hx = tensors
        with torch.no_grad():
            dg = (d * grad).unsqueeze(-1)  # (N, ne, 1)
            return [
                xn,
                dg,
                dg.transpose(1, 2).contiguous(),
                grad * inv_r,
                2.0 * grad * inv_r,
                alpha * v,
                1.0 / g2,
                (w / float(batch_size)).unsqueeze(-1),
                f0r - h0 * g_fac,
                hx + h_off,
            ]

    @torch.no_grad()
    def step(xn, dg, dg_t, gi, gi2, av, ig2, wb, c0, hx):
        b = xn.shape[0]
        xx = torch.cat([xn, xn_eq], 0)
        if pair.ok:  # rows: NN_P on [x̃; x̃_eq] (the last row unused), π on [x̃; x̃_eq]
            acts = pair.forward(xx)
            hp = acts[-1][0, :b]
            o = _linear(acts[-1][1], pi_out.weight, pi_out.bias)
            out = _linear(hp, p_out.weight, p_out.bias)
        else:
            pa = _mlp_forward(pi_layers, xx)
            o = pa[-1]
            ppa = _mlp_forward(p_layers, xn)
            out = ppa[-1]
        s = torch.sigmoid(o[:b] - (o[b:] - pib))
        # frozen ĝ on the error rows (residual units)
        qa = [torch.relu(torch.addmm(hx, s, w1s))]
        for lin in g_rest:
            qa.append(torch.relu(_linear(qa[-1], lin.weight, lin.bias)))
        gerr = _linear(qa[-1], w_out, b_out)
        # NN_P and f_s: core = (AᵀA + B − Bᵀ) D∇V, W = ‖A D∇V‖²
        a = out[:, :rn].reshape(b, rank, ne)
        bb = out[:, rn:].reshape(b, ne, ne)
        sa = torch.bmm(a, dg)  # (b, rank, 1)
        core = torch.baddbmm(torch.bmm(bb - bb.transpose(1, 2), dg), a.transpose(1, 2), sa)
        gap = torch.relu(av - (sa * sa).sum(1))  # (b, 1)
        # r = f0 + ĝ − f_s (residual units), f_s = −d ⊙ core − gap/‖∇V‖² ∇V
        r = torch.addcmul(torch.addcmul(c0, core.squeeze(-1), dinv), gap * ig2, gi).add_(gerr)
        tmp = r * wb  # (w/B) r: loss = Σ tmp ⊙ r, dloss/dr = 2 tmp
        loss = (tmp * r).sum()
        # ---- backward (the factor 2 is folded into dinv2, gi2, w_out2)
        dcore = (tmp * dinv2).unsqueeze(-1)  # (b, ne, 1)
        dgap = _threshold_backward((tmp * gi2).sum(-1, keepdim=True).mul_(ig2), gap, 0.0)
        dskew = torch.bmm(dcore, dg_t)
        dbb = dskew - dskew.transpose(1, 2)
        dsa = torch.bmm(a, dcore).addcmul_(sa, dgap.unsqueeze(-1), value=-2.0)
        da = torch.baddbmm(torch.bmm(sa, dcore.transpose(1, 2)), dsa, dg_t)
        dout = torch.cat([da.reshape(b, rn), dbb.reshape(b, ne * ne)], 1)
        # through frozen ĝ to π's output
        dq = tmp @ w_out2
        for k in range(len(g_rest) - 1, -1, -1):
            dq = _relu_back(dq, qa[k + 1]) @ g_rest[k].weight
        dz = sig_back(_relu_back(dq, qa[0]) @ w1s_t, s)
        do = torch.cat([dz, dz.sum(0, keepdim=True).neg_()], 0)
        if pair.ok:
            pair.backward(acts, hp, dout, do)
        else:
            _mlp_backward(p_layers, ppa, dout)
            _mlp_backward(pi_layers, pa, do)
        return loss

    if pair.ok:
        consts = [t.detach() for t in (xn_eq, pib, w1s, w1s_t, w_out, b_out, w_out2, dinv, dinv2)]
        gw = [lin.weight.detach() for lin in g_rest]
        gb = [lin.bias.detach() for lin in g_rest]
        outs = [
            p_out.weight.detach(),
            p_out.bias.detach(),
            *_grad_buffers([p_out.weight, p_out.bias]),
            pi_out.weight.detach(),
            pi_out.bias.detach(),
            *_grad_buffers([pi_out.weight, pi_out.bias]),
        ]
        core = _script(_stage2_core) if script else _stage2_core
        dhs: dict[int, torch.Tensor] = {}

        @torch.no_grad()
        def paired(xn, dg, dg_t, gi, gi2, av, ig2, wb, c0, hx):
            b = xn.shape[0]
            dh = dhs.get(b)
            if dh is None:  # row b of NN_P's part stays zero: x̃_eq is no NN_P sample
                dh = dhs[b] = torch.zeros(2, b + 1, pair.w[0].shape[1], dtype=xn.dtype)
            return core(
                xn, dg, dg_t, gi, gi2, av, ig2, wb, c0, hx, consts,
                pair.w, pair.wt, pair.b, pair.gw, pair.gb, gw, gb, outs, dh, rank, ne,
            )  # fmt: skip

        paired.prepare = prepare
        return paired
    step.prepare = prepare
    return step


def _tensors(d: Dataset, m: NI4CModel) -> list[torch.Tensor]:
    """(x, u, normalised input effect (f(x,u) − f(x,0)) / s, f(x,0) error rows), float32."""
    x = torch.as_tensor(d.x, dtype=torch.float32)
    u = torch.as_tensor(d.u, dtype=torch.float32)
    g = torch.as_tensor((d.fu - d.f0), dtype=torch.float32) / m.g.out_scale
    f0e = torch.as_tensor(d.f0, dtype=torch.float32).index_select(-1, m.emap.err_idx)
    return [x, u, g, f0e]


def _concat(a: Dataset, b: Dataset) -> Dataset:
    meta = dict(a.meta)
    meta["n_parts"] = int(meta.get("n_parts", 1)) + 1
    return Dataset(
        np.concatenate([a.x, b.x]),
        np.concatenate([a.u, b.u]),
        np.concatenate([a.fu, b.fu]),
        np.concatenate([a.f0, b.f0]),
        meta,
    )


def _system_signature(system) -> dict[str, Any]:
    return to_jsonable(
        {
            "name": system.name,
            "state_dim": system.state_dim,
            "action_dim": system.action_dim,
            "error_indices": list(system.error_indices),
            "angle_indices": list(system.angle_indices),
            "x_eq": np.round(system.x_eq, 12).tolist(),
            "u_eq": np.round(system.u_eq, 12).tolist(),
            "u_low": np.round(system.u_low, 12).tolist(),
            "u_high": np.round(system.u_high, 12).tolist(),
        }
    )
