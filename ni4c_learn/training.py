"""One training-stage runner for both NI4C stages: batch, loss, ``backward()``, ``step()``, log.

A `Stage` says what to train (parameters, a loss on per-sample tensors, the modules to put in
training mode) and on which data; `run_stage` runs it with `torch.optim.Adam`, the paper's
per-epoch learning-rate decay (with a floor), validation after every epoch, the best weights
kept (and written to a checkpoint folder when one is given) and a `TrainingDivergedError` naming
the stage and epoch when a loss turns NaN/inf.
"""

from __future__ import annotations

import contextlib
import io
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ni4c_learn.io import atomic_write_bytes

__all__ = ["Stage", "TrainingLog", "TrainingDivergedError", "run_stage", "denormals_flushed",
           "training_context", "checkpointer", "write_hparams", "stderr_is_terminal",
           "frozen"]


class TrainingDivergedError(RuntimeError):
    """A training loss became NaN or infinite (the message names the stage and epoch)."""


@dataclass
class Stage:
    """What one stage trains.

    Attributes
    ----------
    name : str
        "stage1" or "stage2" (the learning-curve and TensorBoard prefix).
    params : list of nn.Parameter
    loss : callable
        ``loss(*batch) -> scalar`` on row-slices of ``train`` / ``val``.
    train, val : list of torch.Tensor
        Per-sample tensors (first dimension = samples).
    modules : list of nn.Module
        Set to training mode during epochs (dropout), evaluation mode for validation.
    epochs, batch_size : int
    lr, lr_decay, lr_min, weight_decay : float
        Adam's learning rate ``max(lr · lr_decay^epoch, lr_min)`` and L2 weight decay.
    """

    name: str
    params: list[nn.Parameter]
    loss: Callable[..., torch.Tensor]
    train: list[torch.Tensor]
    val: list[torch.Tensor]
    modules: list[nn.Module]
    epochs: int
    batch_size: int
    lr: float
    lr_decay: float = 1.0
    lr_min: float = 0.0
    weight_decay: float = 0.0


@dataclass
class TrainingLog:
    """Learning curves of an agent (``stage1/train_loss`` ...) and an optional TensorBoard writer.

    Curves grow across fits, and TensorBoard steps are the curve positions (``lr`` uses a
    counter over every epoch of every stage), so a second fit never overwrites the first's
    steps.
    """

    curves: dict[str, list[float]] = field(default_factory=dict)
    writer: Any = None
    lr_steps: int = 0

    def epoch(self, stage: str, train_loss: float, val_loss: float, lr: float) -> None:
        tr = self.curves.setdefault(f"{stage}/train_loss", [])
        va = self.curves.setdefault(f"{stage}/val_loss", [])
        tr.append(train_loss)
        va.append(val_loss)
        if self.writer is not None:
            self.writer.add_scalar(f"{stage}/train_loss", train_loss, len(tr) - 1)
            self.writer.add_scalar(f"{stage}/val_loss", val_loss, len(va) - 1)
            self.writer.add_scalar("lr", lr, self.lr_steps)
        self.lr_steps += 1

    def point(self, name: str, value: float) -> None:
        """One more point of curve ``name`` (a stage logged per optimiser step)."""
        curve = self.curves.setdefault(name, [])
        curve.append(value)
        if self.writer is not None:
            self.writer.add_scalar(name, value, len(curve) - 1)


def run_stage(
    stage: Stage,
    gen: torch.Generator,
    log: TrainingLog,
    checkpoint: Callable[[str], None] | None = None,
    progress: bool = False,
) -> float:
    """Train ``stage`` and leave its best (lowest validation loss) weights in place.

    Parameters
    ----------
    stage : Stage
    gen : torch.Generator
        Shuffles the samples every epoch.
    log : TrainingLog
    checkpoint : callable, optional
        ``checkpoint(stage.name)`` after every new best epoch (writes the weights to disk).
    progress : bool
        Show a tqdm bar.

    Returns
    -------
    float
        The best validation loss.
    """
    from tqdm.auto import tqdm

    opt = torch.optim.Adam(stage.params, lr=stage.lr, weight_decay=stage.weight_decay, fused=True)
    n = stage.train[0].shape[0]
    bs = min(int(stage.batch_size), n)
    best, best_state = math.inf, None
    bar = tqdm(range(stage.epochs), desc=f"NI4C {stage.name}", disable=not progress, leave=False)
    for epoch in bar:
        lr = max(stage.lr * stage.lr_decay**epoch, stage.lr_min)
        for group in opt.param_groups:
            group["lr"] = lr
        _mode(stage.modules, train=True)
        perm = torch.randperm(n, generator=gen)
        shuffled = [t[perm] for t in stage.train]  # one gather per epoch, then slices (views)
        total, n_batches = torch.zeros(()), 0
        for k in range(0, n - bs + 1, bs):
            loss = stage.loss(*(t[k : k + bs] for t in shuffled))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.detach()
            n_batches += 1
        _mode(stage.modules, train=False)
        with torch.no_grad():
            val_loss = float(stage.loss(*stage.val))
        train_loss = float(total) / max(n_batches, 1)
        if not (math.isfinite(train_loss) and math.isfinite(val_loss)):
            if best_state is not None:
                _restore(stage.params, best_state)
            raise TrainingDivergedError(
                f"NI4C {stage.name}: loss became non-finite at epoch {epoch + 1}/{stage.epochs} "
                f"(train {train_loss}, val {val_loss}); best weights restored"
            )
        log.epoch(stage.name, train_loss, val_loss, lr)
        if val_loss < best:
            best = val_loss
            best_state = [p.detach().clone() for p in stage.params]
            if checkpoint is not None:
                checkpoint(stage.name)
        bar.set_postfix(train=f"{train_loss:.3g}", val=f"{val_loss:.3g}", refresh=False)
    bar.close()
    if best_state is not None:
        _restore(stage.params, best_state)
    return best


def _mode(modules: Sequence[nn.Module], train: bool) -> None:
    for mod in modules:
        mod.train(train)


def _restore(params: Sequence[nn.Parameter], state: Sequence[torch.Tensor]) -> None:
    with torch.no_grad():
        for p, s in zip(params, state, strict=True):
            p.copy_(s)


def save_state(module: nn.Module, path: Path) -> None:
    """Write ``module``'s state dict (tensors only) to ``path`` atomically."""
    buf = io.BytesIO()
    torch.save({k: v.detach().clone() for k, v in module.state_dict().items()}, buf)
    atomic_write_bytes(path, buf.getvalue())


def denormals_flushed() -> bool:
    """Whether this thread currently flushes subnormal float32 values to zero."""
    return bool(torch.tensor(1e-40, dtype=torch.float32).mul(1.0).item() == 0.0)


@contextlib.contextmanager
def training_context(threads: int | None, log_dir) -> Iterator[Any]:
    """Torch threads set to ``threads`` and subnormals flushed while training (both restored);
    yields a TensorBoard writer for ``log_dir`` (None: no logs), closed after."""
    threads_before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    # subnormal floats (Adam's moments of rarely-used weights decay into them) make the
    # kernels touching them several times slower; flush them to zero while training
    flushed_before = torch.tensor(1e-40).mul(1.0).item() == 0.0
    torch.set_flush_denormal(True)
    writer = None
    if log_dir is not None:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(log_dir))
    try:
        yield writer
    finally:
        if writer is not None:
            writer.close()
        if threads:
            torch.set_num_threads(threads_before)
        torch.set_flush_denormal(flushed_before)


def checkpointer(current: Callable[[], nn.Module], checkpoint_dir) -> Callable[[str], None] | None:
    """``ckpt(stage_name)``: write the weights of the module ``current()`` returns (the model as
    it is at that moment) as ``<stage>_best.pt`` in the folder."""
    if checkpoint_dir is None:
        return None
    Path(checkpoint_dir).mkdir(parents=True, exist_ok=True)
    return lambda name: save_state(current(), Path(checkpoint_dir) / f"{name}_best.pt")


def write_hparams(writer, cfg, curves: dict[str, list[float]]) -> None:
    """The fit's options (an `NI4CConfig`, flat) and best validation losses as TensorBoard
    hparams."""
    hp = {k: (v if isinstance(v, (int, float, str, bool)) else str(v))
          for k, v in cfg.flat().items()}
    final = {f"hparam/{k}": min(c) for k, c in curves.items() if k.endswith("val_loss") and c}
    writer.add_hparams(hp, final, run_name="hparams")


def stderr_is_terminal() -> bool:
    """Whether progress bars have a terminal to draw on."""
    import sys

    return bool(getattr(sys.stderr, "isatty", lambda: False)())


@contextlib.contextmanager
def frozen(module: torch.nn.Module) -> Iterator[None]:
    """Within the block no parameter of ``module`` takes gradients (restored after)."""
    params = list(module.parameters())
    was = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, r in zip(params, was, strict=True):
            p.requires_grad_(r)
