"""The distilled greedy policy (``policy.distill``): a classifier of the Q-network's shape whose
outputs are logits, fitted by cross-entropy to the targets' own best action.

With a target for every action (``targets.actions=all``) the best action of every dataset state,
``a*(s_t) = argmax_a y(s_t, a)`` (ties to the lowest action), is known without a value fit. The
classifier ``C`` has the network shapes of ``Q`` (a :class:`qmax.method.networks.QNetwork`: the same
heads, hidden layers, normaliser) and is fitted by

    L = mean_t (logsumexp_a C(s_t, a) - C(s_t, a*(s_t)))

(the cross-entropy of ``softmax_a C(s_t, .)`` against ``a*``), by mini-batch Adam over the fit's
training states (``fit.batch_size`` states a step, every action of a state in one batch) with
early stopping on the validation states' ``L``. Its policy is ``argmax_a C(s, a)``: the greedy
policy of a network of Q's shape, so its rollouts, episodes and checkpoints are those of any
Q-network (the compiled kernels apply under :mod:`qmax.method.backends`' rule as they stand). The fit
runs on torch's tensor ops with the network's hand-written backward (the compiled fit kernel
computes the MSE's gradient only); a test checks the gradient against autograd.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from qmax.choices import ACTION_INPUT
from qmax.method.networks import QNetwork, greedy_actions, inputs
from qmax.method.optim import Adam, early_stopping


@dataclass(frozen=True)
class DistillResult:
    """How the classifier's fit ended (losses: mean cross-entropy in nats)."""

    train_loss: float
    val_loss: float
    epochs: int
    best_epoch: int  # 0: the starting parameters were kept


def best_actions(y: torch.Tensor, n_actions: int) -> torch.Tensor:
    """``argmax_a y(s_t, a)`` (ties to the lowest action) of action-major all-action rows:
    (A N,) -> (N,) int64."""
    return greedy_actions(y.view(n_actions, -1).T)


def logits(net: QNetwork, flat: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``C(s, a)`` for every action: ``x`` (A, B, d + 1) holds the network inputs ``[s, a]`` of
    every action of B states (action-major, as the fitted rows); returns (B, A)."""
    n_a, b = x.shape[0], x.shape[1]
    if net.head == ACTION_INPUT:
        return net.forward_train(x.reshape(n_a * b, -1), flat)[-1].view(n_a, b).T
    return net.forward_train(x[0], flat)[-3]  # the per-action head's (B, A) outputs


def cross_entropy(
    net: QNetwork, flat: torch.Tensor, x: torch.Tensor, labels: torch.Tensor
) -> torch.Tensor:
    """``mean_t (logsumexp_a C(s_t, a) - C(s_t, labels_t))``; x (A, B, d + 1), labels (B,)."""
    z = logits(net, flat, x)
    return (torch.logsumexp(z, 1) - z.gather(1, labels.unsqueeze(1)).squeeze(1)).mean()


def gradient(
    net: QNetwork,
    x: torch.Tensor,
    labels: torch.Tensor,
    grad_w: list[torch.Tensor],
    grad_b: list[torch.Tensor],
) -> None:
    """The cross-entropy's gradient into the views ``grad_w``, ``grad_b``, by the network's own
    backward: ``dL/dC(s_t, a) = (softmax_a C(s_t, .) - 1[a = labels_t]) / B``. x (A, B, d + 1)."""
    n_a, b = x.shape[0], x.shape[1]
    if net.head == ACTION_INPUT:
        acts = net.forward_train(x.reshape(n_a * b, -1))
        z = acts[-1].view(n_a, b).T  # (B, A)
    else:
        acts = net.forward_train(x[0])
        z = acts[-3]  # (B, A)
    d = torch.softmax(z, 1)
    d[torch.arange(b), labels] -= 1.0
    d /= b
    if net.head == ACTION_INPUT:
        net.backward(acts, d.T.reshape(n_a * b, 1), grad_w, grad_b)
    else:  # every output's gradient: the backward scatters d into the outputs 0 .. A-1
        acts[-2] = torch.arange(n_a).expand(b, n_a)
        net.backward(acts, d, grad_w, grad_b)


def clone_logged_actions(
    net: QNetwork,
    s_t: torch.Tensor,
    a_t: torch.Tensor,
    train_states: torch.Tensor,
    val_states: torch.Tensor,
    n_actions: int,
    **fit,
) -> DistillResult:
    """Behaviour cloning: ``net`` fitted in place as the classifier of :func:`fit_classifier`
    to the logged actions ``a_t`` of the states ``s_t`` (N, d), on the given split of the
    states; ``fit``: :func:`fit_classifier`'s settings. Its greedy policy ``argmax_a C(s, a)``
    imitates the data's most frequent action in each region of the states."""
    x = torch.stack([inputs(s_t, torch.full_like(a_t, a)) for a in range(n_actions)])  # (A, N, .)
    if net.normalizer is not None:
        x = net.normalizer.inputs(x)
    return fit_classifier(
        net, x[:, train_states], a_t[train_states], x[:, val_states], a_t[val_states], **fit
    )


def fit_classifier(
    net: QNetwork,
    x_train: torch.Tensor,
    labels_train: torch.Tensor,
    x_val: torch.Tensor,
    labels_val: torch.Tensor,
    *,
    lr: float,
    betas: tuple[float, float],
    eps: float,
    batch_size: int,
    patience: int,
    max_epochs: int,
    generator: torch.Generator,
) -> DistillResult:
    """Fit ``net`` in place by Adam on the cross-entropy (module docstring) with early stopping
    on the validation loss, restoring the best parameters. x_*: (A, B, d + 1) float32 inputs;
    labels_*: (B,) int64 best actions. Mini-batch order from ``generator``."""
    flat = net.flat
    grad = torch.zeros_like(flat)
    grad_w, grad_b = net.views(grad)

    def batch_gradient(rows: torch.Tensor) -> torch.Tensor:
        gradient(net, x_train[:, rows], labels_train[rows], grad_w, grad_b)
        return grad

    def loss(x: torch.Tensor, labels: torch.Tensor) -> float:
        with torch.no_grad():
            return float(cross_entropy(net, flat, x, labels))

    return fit_by_minibatches(
        flat, x_train.shape[1], batch_gradient, lambda: loss(x_train, labels_train),
        lambda: loss(x_val, labels_val), lr=lr, betas=betas, eps=eps, batch_size=batch_size,
        patience=patience, max_epochs=max_epochs, generator=generator,
    )  # fmt: skip


def fit_by_minibatches(
    flat: torch.Tensor,
    n: int,
    batch_gradient: Callable[[torch.Tensor], torch.Tensor],
    train_loss: Callable[[], float],
    val_loss: Callable[[], float],
    *,
    lr: float,
    betas: tuple[float, float],
    eps: float,
    batch_size: int,
    patience: int,
    max_epochs: int,
    generator: torch.Generator,
) -> DistillResult:
    """The policy fits' loop (the classifier's here, the actor's in :mod:`qmax.method.actor`):
    Adam on the parameters ``flat`` in place, an epoch being the ``n`` training rows in the
    order of ``torch.randperm(n, generator=generator)``, ``batch_size`` at a time
    (``batch_gradient(rows)``: the loss's gradient on those rows), with early stopping on
    ``val_loss()`` (``patience``, ``max_epochs``) restoring the best parameters; the result with
    ``train_loss()`` and ``val_loss()`` then."""
    adam = Adam([flat], lr=lr, betas=betas, eps=eps)

    def epoch() -> None:
        perm = torch.randperm(n, generator=generator)
        for j in range(0, n, batch_size):
            adam.step([batch_gradient(perm[j : j + batch_size])])

    stopped = early_stopping(
        [flat.unsqueeze(0)], epoch, lambda: [val_loss()], patience=patience, max_epochs=max_epochs
    )
    return DistillResult(
        train_loss=train_loss(),
        val_loss=val_loss(),
        epochs=stopped.epochs,
        best_epoch=int(stopped.best_epoch[0]),
    )


def agreement(actions: torch.Tensor, y: torch.Tensor, n_actions: int) -> float:
    """Share of states whose ``actions`` (N,) are the targets' best (:func:`best_actions`)."""
    return float((actions == best_actions(y, n_actions)).double().mean())
