"""The acting policy as a deterministic actor (``policy.actor``), for a continuous action.

On a grid view of ``G`` candidate actions (:mod:`qmax.envs.grid`) the distilled classifier
``C_i`` (:mod:`qmax.method.distill`) is fitted to the targets' best candidate of every dataset
state, ``argmax_a y(s_t, a)``. The actor is a real valued candidate index

    u(s) = (G - 1) / 2 (1 + tanh f(x(s)))          in (0, G - 1)

with ``f`` an MLP of Q's hidden layers and activation and one output, and ``x(s)`` the state's
features: ``(cos s_j, sin s_j)`` of a periodic variable ``j`` (an angle:
:attr:`qmax.envs.Env.periodic`), ``(s_j - mean_j) / std_j`` of any other, with the dataset states'
mean and standard deviation. It is regressed onto the classifier's choices, ``c_t = argmax_a
C_i(s_t, a)``, by the squared error in index units,

    L = mean_t (u(s_t) - c_t)^2,

by mini-batch Adam with the fit's settings over the fit's training states (``fit.batch_size``
a step; gradients by autograd) with early stopping (``policy.patience``) on the validation
states' ``L``, restoring the best parameters.

Why so, measured on the pendulum's random data (seed 4's classifier at iterations 1, 2 and 4,
the rollouts' ``policy_value`` of the actor fitted to its choices, against the classifier's own
-212.6, -158.5, -134.8): one hidden layer on the standardised angle gives -454.3, -294.6,
-138.9; with the angle's cosine and sine -260.3, -161.1, -138.5 (two hidden layers of 64 and
the cosine and sine: -234.6, -158.3 at iterations 1 and 2, at about 4 times the cost per
state-step; not taken). And regressed onto the targets' best
candidates themselves rather than the classifier's choices, the actor averages neighbouring
states' scattered choices into torques no state asked for (it stalled at ``policy_value`` -636
from iteration 5, against -528 at iteration 0).

Its action is the box action at the real index, which the grid view interpolates between the
neighbouring candidates (:func:`qmax.envs.grid.at_index`): a whole index is that candidate
exactly, so the actor can act between the candidates (an offset the grid's spacing hides) and
the rollouts take one actor pass per step instead of one Q pass per candidate. On the equations
its rollouts run compiled (:mod:`qmax.compiled.actor`); its episodes on torch.
"""

from __future__ import annotations

import torch

from qmax.method import activations
from qmax.method.distill import DistillResult, fit_by_minibatches
from qmax.method.networks import DTYPE, layer_keys, layer_views, linear_init, state_layers

HALF_KEY = "actor.half"  # (G - 1) / 2 in a state_dict: marks an actor's checkpoint
SHIFT_KEY, SCALE_KEY = "actor.shift", "actor.scale"  # the features' standardisation (d,)
PERIODIC_KEY = "actor.periodic"  # (d,) 1 for a periodic variable (its cosine and sine), else 0


def features(
    s: torch.Tensor, periodic: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor
) -> torch.Tensor:
    """``x(s)``: (N, d) -> (N, d + p) float32, in the state's order: ``cos s_j, sin s_j`` for a
    periodic ``j`` (``periodic[j]`` 1), ``(s_j - shift_j) scale_j`` otherwise (float32 arithmetic
    on the float32 state, as an exported controller computes it)."""
    s32 = s.to(DTYPE)
    cols = []
    for j in range(s32.shape[1]):
        if bool(periodic[j]):
            cols += [torch.cos(s32[:, j]), torch.sin(s32[:, j])]
        else:
            cols.append((s32[:, j] - shift[j]) * scale[j])
    return torch.stack(cols, 1)


class Actor:
    """``u(s) = half (1 + tanh f(x(s)))``, ``half = (G - 1) / 2`` (module docstring), on one
    flat float32 parameter vector laid out as the Q-network's (:func:`layer_views`), initialised
    as ``nn.Linear`` from ``generator``. ``states``: the dataset's (their mean and standard
    deviation standardise the non-periodic variables; None: none, 0 and 1)."""

    def __init__(
        self,
        hidden,
        activation: str,
        generator: torch.Generator,
        *,
        state_dim: int,
        n_actions: int,
        periodic: tuple[int, ...] = (),
        states: torch.Tensor | None = None,
    ):
        if n_actions < 2:
            raise ValueError(f"an actor needs at least 2 candidate actions, got {n_actions}")
        if activation not in activations.Q_NETWORK:
            raise ValueError(f"unknown activation {activation!r}")
        self.hidden = tuple(int(h) for h in hidden)
        self.activation = str(activation)
        self.state_dim, self.n_actions = int(state_dim), int(n_actions)
        self.half = (self.n_actions - 1) / 2.0
        d = self.state_dim
        self.periodic = torch.zeros(d, dtype=DTYPE)
        self.periodic[list(periodic)] = 1.0
        self.sizes = (d + len(periodic), *self.hidden, 1)
        n = sum(i * o + o for i, o in zip(self.sizes[:-1], self.sizes[1:], strict=True))
        self.flat = torch.empty(n, dtype=DTYPE)
        self.weights, self.biases = layer_views(self.sizes, self.flat)
        for w, b in zip(self.weights, self.biases, strict=True):
            w.copy_(linear_init(w.shape, w.shape[0], generator))
            b.copy_(linear_init(b.shape, w.shape[0], generator))
        if states is None:
            self.shift, self.scale = torch.zeros(d, dtype=DTYPE), torch.ones(d, dtype=DTYPE)
        else:
            self.shift = states.mean(0).to(DTYPE)
            self.scale = (1.0 / states.std(0).clamp_min(1e-12)).to(DTYPE)

    def inputs(self, s: torch.Tensor) -> torch.Tensor:
        """``x(s)`` (:func:`features`): (N, d) -> (N, d + p) float32."""
        return features(s, self.periodic, self.shift, self.scale)

    def index_of(self, x: torch.Tensor, flat: torch.Tensor | None = None) -> torch.Tensor:
        """``u`` on features ``x`` (N, d + p) float32 -> (N,) float32, with the parameters
        ``flat`` (default: the actor's; autograd flows through them)."""
        weights, biases = (
            (self.weights, self.biases) if flat is None else layer_views(self.sizes, flat)
        )
        h = x
        last = len(weights) - 1
        for layer, (w, b) in enumerate(zip(weights, biases, strict=True)):
            h = torch.addmm(b, h, w)
            if layer < last:
                h = activations.apply(h, self.activation)
        return self.half * (1.0 + torch.tanh(h.squeeze(-1)))

    def greedy(self, s: torch.Tensor) -> torch.Tensor:
        """The policy's action: the real candidate index ``u(s)``, (N, d) -> (N,) float64 (the
        grid view's step takes it as the interpolated box action)."""
        with torch.no_grad():
            return self.index_of(self.inputs(s)).to(torch.float64)

    def nearest(self, s: torch.Tensor) -> torch.Tensor:
        """The candidate nearest to ``u(s)`` (halves to even): (N, d) -> (N,) int64."""
        return torch.round(self.greedy(s)).to(torch.int64)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The layers as an ``nn.Sequential``'s (:func:`layer_keys`), and :data:`HALF_KEY`,
        :data:`SHIFT_KEY`, :data:`SCALE_KEY`, :data:`PERIODIC_KEY`: the whole function."""
        out = {}
        for layer, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            w_key, b_key = layer_keys(layer)
            out[w_key], out[b_key] = w.T.clone(), b.clone()
        out[HALF_KEY] = torch.tensor(self.half)
        out[SHIFT_KEY], out[SCALE_KEY] = self.shift.clone(), self.scale.clone()
        out[PERIODIC_KEY] = self.periodic.clone()
        return out


def from_state(state, activation: str) -> Actor:
    """The actor of a checkpoint (:meth:`Actor.state_dict`; ``activation``: the run's
    ``network.activation``)."""
    layers = state_layers(state)
    periodic = tuple(int(j) for j in torch.nonzero(state[PERIODIC_KEY]).flatten())
    hidden = [w.shape[1] for w, _ in layers[:-1]]
    n_actions = round(2 * float(state[HALF_KEY])) + 1
    actor = Actor(hidden, activation, torch.Generator(), state_dim=len(state[PERIODIC_KEY]),
                  n_actions=n_actions, periodic=periodic)  # fmt: skip
    for w, b, (w_s, b_s) in zip(actor.weights, actor.biases, layers, strict=True):
        w.copy_(w_s)
        b.copy_(b_s)
    actor.shift = state[SHIFT_KEY].to(DTYPE).clone()
    actor.scale = state[SCALE_KEY].to(DTYPE).clone()
    return actor


def mse(actor: Actor, flat: torch.Tensor, x: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """``L = mean_t (u(x_t) - labels_t)^2``; x (B, d) standardised, labels (B,) float32."""
    return ((actor.index_of(x, flat) - labels) ** 2).mean()


def fit_actor(
    actor: Actor,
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
    """Fit ``actor`` in place by Adam on :func:`mse` with early stopping on the validation loss,
    restoring the best parameters. x_*: (B, d + p) float32 features (:func:`features`);
    labels_*: (B,) the candidates' indices it is regressed onto (the classifier's choices).
    Mini-batch order from ``generator``; losses in index units^2."""
    flat = actor.flat
    y_train, y_val = labels_train.to(DTYPE), labels_val.to(DTYPE)

    def batch_gradient(rows: torch.Tensor) -> torch.Tensor:
        p = flat.detach().requires_grad_(True)
        return torch.autograd.grad(mse(actor, p, x_train[rows], y_train[rows]), p)[0]

    def loss(x: torch.Tensor, labels: torch.Tensor) -> float:
        with torch.no_grad():
            return float(mse(actor, flat, x, labels))

    return fit_by_minibatches(
        flat, x_train.shape[0], batch_gradient, lambda: loss(x_train, y_train),
        lambda: loss(x_val, y_val), lr=lr, betas=betas, eps=eps, batch_size=batch_size,
        patience=patience, max_epochs=max_epochs, generator=generator,
    )  # fmt: skip
