"""An environment's true equations as the rollout model (``dynamics=equations``, the paper's)."""

from __future__ import annotations

import torch

from qmax.compiled import kernels
from qmax.envs.base import Env
from qmax.method.rollout import Transition, rollout_values


class EquationsModel:
    """An environment's true equations as the rollout model ``M`` with reward ``R``.

    A rollout model (:class:`qmax.method.rollout.RolloutModel`) is a one-step callable
    ``model(s_t, a_t) -> Transition`` that declares what it supports; rollouts and the evaluator
    only see that interface, so a learned model can stand in for this one. The equations have
    compiled kernels (``kernels``), are their own point prediction (``mean``) and draw nothing.
    """

    name = "equations"
    kernels = True  # the compiled rollout kernels step these equations (compiled_rollouts)
    episode_kernels = True  # and the compiled episode kernels (the evaluator, model_survival)
    generator = None  # no random stream of its own
    deterministic = True  # the same policy from the same states: the same numbers

    def __init__(self, env: Env):
        self.env = env

    @property
    def mean(self) -> EquationsModel:
        """The point prediction: the equations themselves."""
        return self

    def rollout_values(self, policy, s_0: torch.Tensor, horizon: int, gamma: float) -> torch.Tensor:
        """``V_MB^pi(s_0)`` on the equations (:func:`qmax.method.rollout.rollout_values`)."""
        return rollout_values(self, policy, s_0, horizon, gamma)

    def compiled_rollouts(self, net, s_0: torch.Tensor, horizon: int, gamma: float, floor=None):
        """``V_MB^{greedy(net)}(s_0)`` in the compiled kernels (:func:`qmax.compiled.kernels.rollout_values`;
        ``floor``: see :func:`qmax.method.backends.rollout_values`)."""
        return kernels.rollout_values(self.env, net, s_0, horizon, gamma, floor=floor)

    def compiled_episodes(self, net, starts: torch.Tensor, steps: int):
        """Episode lengths and termination flags of ``greedy(net)`` from ``starts`` in the
        compiled kernels (:func:`qmax.compiled.kernels.episode_lengths`)."""
        return kernels.episode_lengths(self.env, net, starts, steps)

    def quality_metrics(self, data) -> dict[str, float]:
        """Once-per-run metrics of the model (a learned one's errors): none for the equations."""
        return {}

    def iteration_metrics(self, net, data, policy_value, horizon, gamma, backend) -> dict:
        """Per-iteration checks of the model against the truth: none (it is the truth)."""
        return {}

    def __call__(self, s_t: torch.Tensor, a_t: torch.Tensor) -> Transition:
        s_tp1 = self.env.step(s_t, a_t)
        return Transition(
            s_tp1=s_tp1, r_t=self.env.reward(s_t, a_t, s_tp1), terminal_t=self.env.terminal(s_tp1)
        )
