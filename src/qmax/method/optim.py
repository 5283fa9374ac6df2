"""Adam and early stopping, written once for every fit in qmax: the Q-network's (:mod:`qmax.method.fit`,
both losses) and the learned model's members and termination classifier (:mod:`qmax.models.learned`).

Adam (Kingma & Ba 2015) as ``torch.optim.Adam`` computes it (no weight decay, no amsgrad), op
for op, so a step here is bit for bit a step of ``torch.optim.Adam``: with the gradient ``g``
and the step count ``t`` (1 at the first step),

    ``m <- b1 m + (1 - b1) g``  (``m.lerp_(g, 1 - b1)``),
    ``v <- b2 v + (1 - b2) g^2``  (``v.mul_(b2).addcmul_(g, g, value=1 - b2)``),
    ``p <- p - lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)``
    (``p.addcdiv_(m, sqrt(v).div_((1 - b2^t) ** 0.5).add_(eps), value=-lr / (1 - b1^t))``).

The compiled fit epochs of :mod:`qmax.compiled.kernels` run the same rule in their own loop (float32
arithmetic per element, fast-math: equal to this to rounding, not bit for bit).

Early stopping (:func:`early_stopping`): after every epoch the validation loss is measured;
a member (one of ``E`` models trained at once; the Q-network is ``E = 1``) stops when its loss
has not improved for ``patience`` epochs, the fit ends when every member has stopped or after
``max_epochs``, and each member's best parameters (possibly the starting ones, "epoch 0") are
restored.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

# torch.optim.Adam's defaults: the learned model's fit uses them (dynamics sets only its lr)
TORCH_BETAS, TORCH_EPS = (0.9, 0.999), 1e-8


class Adam:
    """Adam's state for ``params`` (moments zero, ``t = 0``: a fresh ``torch.optim.Adam``);
    :meth:`step` updates them in place from their gradients."""

    def __init__(
        self,
        params: Sequence[torch.Tensor],
        *,
        lr: float,
        betas: tuple[float, float],
        eps: float,
    ):
        self.params = list(params)
        self.lr, self.betas, self.eps = lr, betas, eps
        self.m = [torch.zeros_like(p) for p in self.params]
        self.v = [torch.zeros_like(p) for p in self.params]
        self.denom = [torch.empty_like(p) for p in self.params]  # a buffer per step
        self.t = 0  # steps taken

    def step(self, grads: Sequence[torch.Tensor]) -> None:
        """One Adam step of every parameter, ``grads[i]`` the gradient of ``params[i]`` (under
        ``torch.no_grad()`` where the parameters require gradients)."""
        self.t += 1
        beta1, beta2 = self.betas
        bc2_sqrt = (1.0 - beta2**self.t) ** 0.5
        step = -self.lr / (1.0 - beta1**self.t)
        for p, g, m, v, denom in zip(self.params, grads, self.m, self.v, self.denom, strict=True):
            m.lerp_(g, 1.0 - beta1)
            v.mul_(beta2).addcmul_(g, g, value=1.0 - beta2)
            torch.sqrt(v, out=denom).div_(bc2_sqrt).add_(self.eps)
            p.addcdiv_(m, denom, value=step)


@dataclass(frozen=True)
class Stopped:
    """How an early-stopped fit ended."""

    best: list[torch.Tensor]  # each parameter's best values per member: copies (E, ...)
    best_val: torch.Tensor  # (E,) each member's best validation loss (validate()'s dtype)
    best_epoch: torch.Tensor  # (E,) int64: epoch of the restored parameters (0: the start)
    epochs: int  # epochs run


def _floats(values: torch.Tensor | Sequence[float]) -> list[float]:
    return values.tolist() if isinstance(values, torch.Tensor) else [float(v) for v in values]


def early_stopping(
    params: Sequence[torch.Tensor],
    run_epoch: Callable[[], None],
    validate: Callable[[], torch.Tensor | Sequence[float]],
    *,
    patience: int,
    max_epochs: int,
) -> Stopped:
    """Run epochs until every member has stopped (no improvement of its validation loss for
    ``patience`` epochs) or ``max_epochs`` ran, then restore each member's best parameters.

    ``params``: the parameters, member ``e``'s values at index ``e`` of the first dimension (a
    single model: views of shape (1, ...)); ``run_epoch()`` trains all members one epoch (a
    stopped member may go on training: its best parameters are what is kept); ``validate()``:
    the members' validation losses (E,), a tensor or floats, lower is better (NaN never
    improves). A member improves when its loss is below its best so far, strictly (compared as
    the values are: a float32 loss is a double exactly). The best values are written back into
    ``params`` in place, and returned as copies (:attr:`Stopped.best`)."""
    if patience < 1:
        raise ValueError(f"patience must be >= 1, got {patience}")
    best = [p.detach().clone() for p in params]
    first = validate()
    dtype = first.dtype if isinstance(first, torch.Tensor) else torch.float64
    best_val = _floats(first)
    members = len(best_val)
    best_epoch = [0] * members
    stopped = [False] * members
    epoch = 0
    while epoch < max_epochs and not all(stopped):
        epoch += 1
        run_epoch()
        for e, val in enumerate(_floats(validate())):
            if stopped[e]:
                continue
            if val < best_val[e]:
                best_val[e], best_epoch[e] = val, epoch
                for b, p in zip(best, params, strict=True):
                    b[e].copy_(p.detach()[e])
            stopped[e] = epoch - best_epoch[e] >= patience
    with torch.no_grad():
        for b, p in zip(best, params, strict=True):
            p.copy_(b)
    return Stopped(
        best=best,
        best_val=torch.tensor(best_val, dtype=dtype),
        best_epoch=torch.tensor(best_epoch, dtype=torch.int64),
        epochs=epoch,
    )
