"""The whole method in one file: model-based rollout targets and their point-wise maximum.

Read this before the library. It is plain PyTorch, top to bottom, with the paper's equation
numbers beside the lines, and it is the oracle of the fast paths: the tests check that the
loop's rollouts, targets, policy values and success rates (torch and compiled, on small
configs) equal what this file computes from the same networks, and the benchmark times the
library against it. It is not part of a run's identity and no run uses it.

For a dataset ``D = {(s_t, a_t, r_t, s_tp1, terminal_t)}`` and a transition model ``M`` with
reward ``R`` (an environment's true equations here):

* ``Q_0`` is fitted to the rewards ``r_t``; then for ``i = 0, 1, ...``:
* ``pi_i(s) = argmax_a Q_i(s, a)`` (ties to the lowest action);
* ``v_i = V_MB^{pi_i}(s_tp1)`` (Eq. 4): ``sum_{k<K} gamma^k R(s_k, pi_i(s_k), s_{k+1})`` from
  ``s_0 = s_tp1`` on ``M``; the reward into a terminal state counts, nothing after it;
* targets ``y_i``: ``mode=baseline`` (Eq. 5) ``r_t + gamma v_i``; ``mode=max`` (Eq. 6)
  ``m_i = max(m_{i-1}, v_i)``, ``r_t + gamma m_i``; ``mode=fqi`` (Eq. 2)
  ``r_t + gamma max_a Q_i(s_tp1, a)``; a terminal transition's target is ``r_t``;
* ``policy_value_i = mean_t (r_t + gamma v_i)`` (terminal: ``r_t``) picks the policy to keep;
* ``Q_{i+1}`` is fitted to ``y_i`` (Adam, MSE, mini-batches, early stopping on a held-out part,
  warm start from ``Q_i``);
* a policy's success rate: the share of episodes from the environment's reset distribution that
  survive ``steps`` steps (cart-pole) or reach the goal within them (acrobot, mountain car).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass

import torch

Policy = Callable[[torch.Tensor], torch.Tensor]  # (N, d) float64 -> (N,) int64


# -- the Q-network -----------------------------------------------------------------------------
class QNet(torch.nn.Module):
    """``Q(s, a)``: an MLP on the state with the action appended (cart-pole: 4 + 1 inputs), one
    output, float32; the plain ``nn.Sequential`` of the library's network (``to_module()``)."""

    def __init__(self, mlp: torch.nn.Module, n_actions: int):
        super().__init__()
        self.mlp, self.n_actions = mlp, n_actions

    @classmethod
    def of(cls, net) -> QNet:
        """The reference network with the parameters of a library ``QNetwork`` (action input)."""
        return cls(net.to_module(), net.n_actions)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (N, d + 1) -> (N,)
        return self.mlp(x).squeeze(-1)

    def q_values(self, s: torch.Tensor) -> torch.Tensor:
        """``Q(s, a)`` for every action, one forward pass per action: (N, d) -> (N, A)."""
        with torch.no_grad():
            s32 = s.float()
            columns = [
                self(torch.cat([s32, torch.full((len(s), 1), float(a))], 1))
                for a in range(self.n_actions)
            ]
            return torch.stack(columns, 1)

    def greedy(self, s: torch.Tensor) -> torch.Tensor:
        """``pi(s) = argmax_a Q(s, a)``; torch's argmax returns the first maximum: ties go to
        the lowest action."""
        return self.q_values(s).argmax(1)


# -- Eq. 4: the rollout value of a policy ----------------------------------------------------
def rollout_values(env, policy: Policy, s_0: torch.Tensor, horizon: int, gamma: float,
                   on_step: Callable[[int], None] | None = None) -> torch.Tensor:  # fmt: skip
    """``V_MB^pi(s_0)`` for every row of ``s_0`` (N, d) float64 -> (N,) float64, on the
    environment's equations ``env.step``, ``env.reward``, ``env.terminal`` (``on_step``: told
    the number of live rows at every step; the benchmark counts state-steps)."""
    value = torch.zeros(len(s_0), dtype=torch.float64)
    alive = torch.ones(len(s_0), dtype=torch.bool)
    s = s_0
    for k in range(horizon):
        if on_step is not None:
            on_step(int(alive.sum()))
        a = policy(s)
        s_next = env.step(s, a)
        # the reward of the step into a terminal state counts; after it, nothing (absorbing)
        value += torch.where(alive, gamma**k * env.reward(s, a, s_next), 0.0)
        alive &= ~env.terminal(s_next)
        s = s_next
        if not alive.any():
            break
    return value


# -- Eq. 2, 5, 6: the targets ------------------------------------------------------------------
def baseline_targets(r_t, v, terminal_t, gamma):
    """Eq. 5: ``y_i = r_t + gamma v_i`` (terminal: ``r_t``)."""
    return torch.where(terminal_t, r_t, r_t + gamma * v)


def max_targets(r_t, v, m_prev, terminal_t, gamma):
    """Eq. 6: ``m_i = max(m_{i-1}, v_i)`` point-wise, ``y_i = r_t + gamma m_i``; returns
    ``(y_i, m_i)`` (``m_prev`` None at the first iteration: ``m_0 = v_0``)."""
    m = v if m_prev is None else torch.maximum(m_prev, v)
    return torch.where(terminal_t, r_t, r_t + gamma * m), m


def fqi_targets(r_t, q: QNet, s_tp1, terminal_t, gamma):
    """Eq. 2, the bootstrapped reference: ``y_i = r_t + gamma max_a Q_i(s_tp1, a)``."""
    return torch.where(terminal_t, r_t, r_t + gamma * q.q_values(s_tp1).max(1).values.double())


def policy_value(r_t, v, terminal_t, gamma) -> float:
    """``mean_t (r_t + gamma v_i)`` (terminal: ``r_t``): the model's estimate of ``pi_i``'s
    return on the data's states, available without a simulator."""
    return float(baseline_targets(r_t, v, terminal_t, gamma).mean())


# -- the success rate --------------------------------------------------------------------------
def evaluate(env, policy: Policy, starts: torch.Tensor, steps: int,
             on_step: Callable[[int], None] | None = None) -> tuple[float, torch.Tensor]:  # fmt: skip
    """Episodes of ``policy`` on the equations from ``starts`` (E, d): the success rate and
    each episode's length (``steps`` for one that never terminated). Success by termination
    only: ``survive`` or ``goal``."""
    if env.success not in ("survive", "goal"):
        raise ValueError(f"the reference counts survive or goal, not {env.success!r}")
    s = starts
    alive = torch.ones(len(s), dtype=torch.bool)
    lengths = torch.full((len(s),), steps, dtype=torch.int64)
    for t in range(1, steps + 1):
        if on_step is not None:
            on_step(int(alive.sum()))
        s = env.step(s, policy(s))
        ended = alive & env.terminal(s)
        lengths[ended] = t
        alive &= ~ended
        if not alive.any():
            break
    success = ~alive if env.success == "goal" else alive
    return float(success.double().mean()), lengths


# -- the fit -----------------------------------------------------------------------------------
def fit(q: QNet, x, y, val_fraction, patience, max_epochs, batch_size, lr, seed) -> dict:
    """Regress ``q`` on ``(x, y)`` with a seeded ``val_fraction`` held out (:func:`fit_split`)."""
    perm = torch.randperm(len(x), generator=torch.Generator().manual_seed(seed))
    n_val = int(round(val_fraction * len(x)))
    va, tr = perm[:n_val], perm[n_val:]
    return fit_split(q, x[tr], y[tr], x[va], y[va], patience, max_epochs, batch_size, lr, seed)


def fit_split(q: QNet, x_tr, y_tr, x_va, y_va, patience, max_epochs, batch_size, lr, seed):
    """Adam on the MSE in shuffled mini-batches (seeded); stop when the validation error has
    not improved for ``patience`` epochs, and restore the best parameters (in place)."""
    loader = torch.utils.data.DataLoader(
        torch.utils.data.TensorDataset(x_tr, y_tr), batch_size=batch_size, shuffle=True,
        generator=torch.Generator().manual_seed(seed),
    )  # fmt: skip
    opt = torch.optim.Adam(q.parameters(), lr=lr)
    mse = torch.nn.MSELoss()

    def val_loss() -> float:
        with torch.no_grad():
            return mse(q(x_va), y_va).item()

    best, best_epoch, best_state, epoch, steps = val_loss(), 0, copy.deepcopy(q.state_dict()), 0, 0
    while epoch < max_epochs:
        epoch += 1
        for xb, yb in loader:
            opt.zero_grad()
            mse(q(xb), yb).backward()
            opt.step()
            steps += 1
        v = val_loss()
        if v < best:
            best, best_epoch, best_state = v, epoch, copy.deepcopy(q.state_dict())
        elif epoch - best_epoch >= patience:
            break
    q.load_state_dict(best_state)
    return {"val_mse": best, "epochs": epoch, "steps": steps}


def inputs(s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """The network's input ``[s, a]``: (N, d), (N,) -> (N, d + 1) float32."""
    return torch.cat([s.float(), a.float().unsqueeze(1)], 1)


# -- one iteration, and the whole loop ----------------------------------------------------------
@dataclass
class Iteration:
    """What iteration ``i`` computes from ``Q_i`` (before ``Q_{i+1}`` is fitted)."""

    y: torch.Tensor  # (N,) the targets y_i
    m: torch.Tensor | None  # (N,) max mode's running max m_i
    target_mean: float
    policy_value: float
    success_rate: float | None


def iteration(env, data, q: QNet, mode: str, m_prev, horizon: int, gamma: float, starts=None,
              steps: int = 0) -> Iteration:  # fmt: skip
    """Steps 1-4 of an iteration: ``pi_i = greedy(Q_i)``, ``v_i`` (Eq. 4), the mode's targets
    (Eq. 2, 5 or 6), ``policy_value`` and, given ``starts``, the success rate over ``steps``."""
    live = ~data.terminal_t
    v = torch.zeros(len(data), dtype=torch.float64)
    v[live] = rollout_values(env, q.greedy, data.s_tp1[live], horizon, gamma)  # Eq. 4
    m = None
    if mode == "baseline":
        y = baseline_targets(data.r_t, v, data.terminal_t, gamma)  # Eq. 5
    elif mode == "max":
        y, m = max_targets(data.r_t, v, m_prev, data.terminal_t, gamma)  # Eq. 6
    elif mode == "fqi":
        y = fqi_targets(data.r_t, q, data.s_tp1, data.terminal_t, gamma)  # Eq. 2
    else:
        raise ValueError(f"mode={mode!r}: the reference has baseline, max and fqi")
    success = None if starts is None else evaluate(env, q.greedy, starts, steps)[0]
    return Iteration(
        y, m, float(y.mean()), policy_value(data.r_t, v, data.terminal_t, gamma), success
    )


def run(env, data, q: QNet, *, mode: str, iterations: int, horizon: int = 500,
        gamma: float = 0.99, starts=None, steps: int = 5000, val_fraction: float = 0.3,
        patience: int = 50, max_epochs: int = 1000, batch_size: int = 100, lr: float = 0.01,
        seed: int = 0) -> list[Iteration]:  # fmt: skip
    """The method, end to end: ``Q_0`` fitted to the rewards, then ``iterations`` iterations
    (the last one's ``Q_{i+1}`` is not fitted: it would not be evaluated); ``q`` is trained in
    place (warm start). The policy to keep is the iteration with the highest ``policy_value``."""
    x = inputs(data.s_t, data.a_t)
    fit(q, x, data.r_t.float(), val_fraction, patience, max_epochs, batch_size, lr, seed)
    out, m = [], None
    for i in range(iterations):
        it = iteration(env, data, q, mode, m, horizon, gamma, starts, steps)
        out.append(it)
        m = it.m
        if i + 1 < iterations:  # Q_{i+1}, fitted to y_i
            fit(q, x, it.y.float(), val_fraction, patience, max_epochs, batch_size, lr, seed)
    return out


def selected(results: list[Iteration]) -> int:
    """The iteration the offline selection keeps: the highest ``policy_value``, the earliest on
    ties."""
    return max(range(len(results)), key=lambda i: (results[i].policy_value, -i))
