"""Supervised regression of the Q-network on targets: Adam, mini-batches, MSE, early stopping.

``fit`` is the plain algorithm a user would write with ``torch.optim.Adam`` and a shuffled
DataLoader (fresh Adam state per call, a new permutation per epoch, the last batch possibly
smaller), written on the network's flat parameter vector so that one step is a handful of
tensor ops. Early stopping: after every epoch the validation MSE is measured; training stops
when it has not improved for ``patience`` epochs, and the best parameters (possibly the starting
ones, "epoch 0") are restored. Adam and early stopping are :mod:`qmax.method.optim`'s.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import torch

from qmax import choices
from qmax.method import backends
from qmax.method.networks import QNetwork
from qmax.method.optim import Adam, early_stopping

BACKENDS = choices.BACKENDS


@dataclass(frozen=True)
class FitResult:
    train_mse: float  # MSE of the returned network on the training part
    val_mse: float  # MSE of the returned network on the validation part
    best_epoch: int  # epoch whose parameters were returned (0: the starting parameters)
    epochs: int  # epochs run
    steps: int  # Adam steps taken
    val_cql_gap: float | None = None  # with a CQL term: mean(logsumexp_a Q - Q(s, a_t)), validation


def split_indices(
    n: int, val_fraction: float, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """A seeded random train/validation split of ``range(n)``: (n_train,), (n_val,) int64."""
    perm = torch.randperm(n, generator=generator)
    n_val = max(1, round(n * val_fraction))
    return perm[n_val:].sort().values, perm[:n_val].sort().values


def mse(net: QNetwork, x: torch.Tensor, y: torch.Tensor) -> float:
    """``mean((Q(x) - y)^2)`` for x (N, 5), y (N,)."""
    return float(torch.nn.functional.mse_loss(net(x), y))


def fit(
    net: QNetwork,
    x_train: torch.Tensor,
    y_train: torch.Tensor,
    x_val: torch.Tensor,
    y_val: torch.Tensor,
    *,
    lr: float,
    betas: tuple[float, float],
    eps: float,
    batch_size: int,
    patience: int,
    max_epochs: int,
    generator: torch.Generator,
    backend: str,
    cql_alpha: float = 0.0,
) -> FitResult:
    """Fit ``net`` in place to ``y`` by Adam on the MSE with early stopping.

    x_*: (N, 5) float32 inputs ``[s, a]``; y_*: (N,) float32 targets.
    Adam (as ``torch.optim.Adam``, :class:`qmax.method.optim.Adam`): ``m <- b1 m + (1-b1) g``,
    ``v <- b2 v + (1-b2) g^2``, ``p <- p - lr (m / (1-b1^t)) / (sqrt(v / (1-b2^t)) + eps)``.

    ``backend="numba"`` runs the epochs through :mod:`qmax.compiled.kernels` when the network has one
    hidden layer (the same algorithm, compiled); otherwise, and with ``"torch"``, the tensor ops
    of :func:`_torch_epochs` run them.

    ``cql_alpha > 0`` adds the discrete CQL term (Kumar et al. 2020) to the loss,
    ``L = mean_t (Q(s_t, a_t) - y_t)^2 + alpha mean_t (logsumexp_a Q(s_t, a) - Q(s_t, a_t))``,
    which pushes down the Q-values of the actions the data does not show, and the fit stops
    early on the validation ``L``; the compiled kernel computes its gradient in the same epoch,
    the torch path uses autograd (slower: see ``src/bench.py``).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if cql_alpha < 0:
        raise ValueError(f"cql_alpha must be >= 0, got {cql_alpha}")
    compiled = backends.compiled_fit(net, backend, cql_alpha)  # the one rule (qmax.method.backends)
    objective = None  # the validation MSE, by torch
    if cql_alpha > 0:

        def objective() -> float:
            with torch.no_grad():
                mse_, gap = cql_terms(net, net.flat, x_val, y_val)
            return float(mse_ + cql_alpha * gap)

    if compiled:
        from qmax.compiled import kernels

        runner = kernels.EpochRunner(
            net, x_train, y_train, lr=lr, betas=betas, eps=eps, batch_size=batch_size,
            cql_alpha=cql_alpha,
        )  # fmt: skip
        run_epoch, steps_taken = runner.epoch, lambda: runner.t
        if cql_alpha == 0 and net.activation == "relu":
            # the validation MSE, compiled: torch's took a fifth of an epoch (a compiled tanh is
            # a scalar libm call per unit, slower than torch's vectorised one: tanh stays there)
            x_val_np = x_val.numpy()
            y_val_np = y_val.numpy()

            def objective() -> float:
                return runner.mse(x_val_np, y_val_np)

    else:
        run_epoch, steps_taken = _torch_epochs(
            net, x_train, y_train, lr=lr, betas=betas, eps=eps, batch_size=batch_size,
            cql_alpha=cql_alpha,
        )  # fmt: skip
    result = _early_stopping(
        net, x_train, y_train, x_val, y_val, run_epoch, steps_taken, patience, max_epochs,
        generator, objective,
    )  # fmt: skip
    if cql_alpha > 0:
        with torch.no_grad():
            gap = float(cql_terms(net, net.flat, x_val, y_val)[1])
        result = dataclasses.replace(result, val_cql_gap=gap)
    return result


def _torch_epochs(
    net: QNetwork,
    x_train: torch.Tensor,
    y_train: torch.Tensor,
    *,
    lr: float,
    betas: tuple[float, float],
    eps: float,
    batch_size: int,
    cql_alpha: float,
) -> tuple[Callable[[torch.Tensor], None], Callable[[], int]]:
    """``(epoch(perm), steps_taken())``: one epoch of mini-batch Adam over the rows ``perm`` on
    the tensor ops, and the steps taken so far. The gradient of the MSE by the network's
    hand-written backward; with ``cql_alpha > 0``, that of the MSE plus the CQL term by
    autograd."""
    flat = net.flat
    adam = Adam([flat], lr=lr, betas=betas, eps=eps)
    n = x_train.shape[0]
    if cql_alpha == 0:
        grad = torch.zeros_like(flat)
        grad_w, grad_b = net.views(grad)
        y_rows = y_train.unsqueeze(1)  # (N, 1), as the network's output

        def gradient(xb: torch.Tensor, yb: torch.Tensor) -> torch.Tensor:
            acts = net.forward_train(xb)
            d = torch.sub(acts[-1], yb).mul_(2.0 / xb.shape[0])  # dL/dQ for L = mean((Q - y)^2)
            net.backward(acts, d, grad_w, grad_b)
            return grad

    else:
        y_rows = y_train

        def gradient(xb: torch.Tensor, yb: torch.Tensor) -> torch.Tensor:
            p = flat.detach().requires_grad_(True)
            mse_, gap = cql_terms(net, p, xb, yb)
            return torch.autograd.grad(mse_ + cql_alpha * gap, p)[0]

    def epoch(perm: torch.Tensor) -> None:
        xs, ys = x_train[perm], y_rows[perm]
        for j in range(0, n, batch_size):
            adam.step([gradient(xs[j : j + batch_size], ys[j : j + batch_size])])

    return epoch, lambda: adam.t


def _early_stopping(
    net: QNetwork,
    x_train: torch.Tensor,
    y_train: torch.Tensor,
    x_val: torch.Tensor,
    y_val: torch.Tensor,
    run_epoch: Callable[[torch.Tensor], None],
    steps_taken: Callable[[], int],
    patience: int,
    max_epochs: int,
    generator: torch.Generator,
    objective: Callable[[], float] | None = None,
) -> FitResult:
    """:func:`qmax.method.optim.early_stopping` of the network (one member): epochs (a fresh
    permutation each) until the validation MSE (or ``objective()``, the validation value of
    another loss) has not improved for ``patience`` epochs or ``max_epochs`` ran; then the best
    parameters are restored."""
    if objective is None:

        def objective() -> float:
            return mse(net, x_val, y_val)

    n = x_train.shape[0]
    stopped = early_stopping(
        [net.flat.unsqueeze(0)],
        lambda: run_epoch(torch.randperm(n, generator=generator)),
        lambda: [objective()],
        patience=patience,
        max_epochs=max_epochs,
    )
    return FitResult(
        train_mse=mse(net, x_train, y_train),
        val_mse=mse(net, x_val, y_val),
        best_epoch=int(stopped.best_epoch[0]),
        epochs=stopped.epochs,
        steps=steps_taken(),
    )


def cql_terms(
    net: QNetwork, flat: torch.Tensor, x: torch.Tensor, y: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(mean (Q(s_t, a_t) - y_t)^2, mean (logsumexp_a Q(s_t, a) - Q(s_t, a_t)))`` for inputs
    ``x = [s_t, a_t]`` (B, d + 1) and targets ``y`` (B,), with the parameters ``flat``
    (differentiable). ``Q(s_t, a_t)`` is read from the same all-action forward pass."""
    d, n_a = net.state_dim, net.n_actions
    s = x[:, :d]
    a_in = torch.arange(n_a, dtype=x.dtype).repeat(len(x)).unsqueeze(1)  # (B A, 1)
    q_all = net.forward_train(torch.cat((s.repeat_interleave(n_a, 0), a_in), 1), flat)[-1]
    q_all = q_all.view(len(x), n_a)  # (B, A)
    q = q_all.gather(1, x[:, d:].long()).squeeze(1)  # (B,)
    return (q - y).square().mean(), (torch.logsumexp(q_all, 1) - q).mean()
