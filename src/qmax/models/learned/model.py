"""The fitted ensemble as a rollout model: the torch step (``StepModel``), the model the loop
uses (``LearnedModel``, compiled kernels where they apply) and its builder."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import torch

from qmax.compiled import learned as learned_kernels
from qmax.data import Transitions
from qmax.envs import Env
from qmax.method.networks import QNetwork
from qmax.method.rollout import Policy, Transition, rollout_values, rollout_values_of
from qmax.models.learned import angles
from qmax.models.learned.ensemble import Ensemble, TerminationClassifier
from qmax.models.learned.fit import FitReport, load_or_fit
from qmax.models.learned.quality import iteration_metrics, quality_metrics
from qmax.models.learned.settings import CHUNK, MEMBERS_USE, PESSIMISM, UseSettings, settings

log = logging.getLogger(__name__)


# -- the ensemble as a rollout model ------------------------------------------------------------
class StepModel:
    """One step of the ensemble as a transition model ``model(s_t, a_t) -> Transition``.

    ``select``: ``"mean"`` (ensemble mean), ``"random_step"`` (a random member per row, drawn
    from ``generator`` at every call) or a member index. A learned reward is clipped to
    ``reward_range`` (None: not clipped). ``penalty`` ``c >= 0``: the reward is ``r - c u`` with
    the members' disagreement ``u = mean_j std_e(z_e,j)`` (needs all members; computed only
    then). Rows go through in chunks of :data:`CHUNK` (less memory traffic; a row in a small
    chunk may round otherwise, as in a small batch).
    """

    def __init__(
        self,
        ens: Ensemble,
        env: Env,
        *,
        select: str | int,
        reward: str,
        penalty: float = 0.0,
        generator: torch.Generator | None = None,
        terminal: Callable[[torch.Tensor], torch.Tensor] | None = None,
        reward_range: tuple[float, float] | None = None,
    ):
        if select == "random_step" and generator is None:
            raise ValueError("select='random_step' needs a generator")
        self.ens, self.env, self.select, self.reward = ens, env, select, reward
        self.penalty, self.generator = penalty, generator
        self.terminal = env.terminal if terminal is None else terminal  # known bounds or learned
        self.reward_range = reward_range

    def __call__(self, s_t: torch.Tensor, a_t: torch.Tensor) -> Transition:
        n = s_t.shape[0]
        draws = None  # random_step: a member per row, drawn for all rows at once
        if self.select == "random_step":
            draws = torch.randint(self.ens.members, (n,), generator=self.generator)
        if n <= CHUNK:
            return self._rows(s_t, a_t, draws)
        # rows in chunks that stay in cache: measured ~1.9x faster on 19k rows than one pass; a
        # row's numbers are one pass's but where BLAS rounds a small chunk's products otherwise
        parts = [
            self._rows(s_t[i : i + CHUNK], a_t[i : i + CHUNK],
                       None if draws is None else draws[i : i + CHUNK])
            for i in range(0, n, CHUNK)
        ]  # fmt: skip
        return Transition(
            s_tp1=torch.cat([p.s_tp1 for p in parts]),
            r_t=torch.cat([p.r_t for p in parts]),
            terminal_t=torch.cat([p.terminal_t for p in parts]),
        )

    def _rows(self, s_t: torch.Tensor, a_t: torch.Tensor, draws: torch.Tensor | None) -> Transition:
        n, d = s_t.shape
        if isinstance(self.select, int) and self.penalty == 0:
            z = self.ens.predict_z(s_t, a_t, self.select)[0]  # (N, out): this member only
        else:
            z_all = self.ens.predict_z(s_t, a_t)  # (E, N, out)
            if self.select == "mean":
                z = z_all.mean(0)
            elif self.select == "random_step":
                z = z_all[draws, torch.arange(n)]
            else:
                z = z_all[self.select]
        y = self.ens.unstandardise(z)  # (N, out) float64
        s_tp1 = angles.wrap_columns(s_t + y[:, :d], self.ens.periodic)
        if self.reward == "known":
            r_t = self.env.reward(s_t, a_t, s_tp1)
        else:
            r_t = y[:, d]
            if self.reward_range is not None:
                r_t = r_t.clamp(*self.reward_range)
        if self.penalty > 0:  # the spread only where it is used
            u = z_all[..., :d].std(0, correction=0).mean(-1).double()  # (N,)
            r_t = r_t - self.penalty * u
        return Transition(s_tp1=s_tp1, r_t=r_t, terminal_t=self.terminal(s_tp1))


class LearnedModel:
    """The learned ``M`` and ``R``: a one-step model and the rollout values of a policy on it.

    ``model(s_t, a_t)`` is one step (the ensemble mean, or a random member per row for the random
    member uses); :meth:`rollout_values` is ``V_MB^pi(s_0)`` with members used as configured.
    ``reward_range``: the data's ``(min r_t, max r_t)``, to which a learned reward is clipped
    (``dynamics.reward_clip``; None: not clipped).
    """

    name = "learned"

    def __init__(
        self,
        ens: Ensemble,
        use: UseSettings,
        env: Env,
        *,
        reward: str,
        generator: torch.Generator,
        seed: int = 0,
        report: FitReport | None = None,
        val_idx: torch.Tensor | None = None,
        from_cache: bool = False,
        classifier: TerminationClassifier | None = None,
        reward_range: tuple[float, float] | None = None,
    ):
        if use.members_use not in MEMBERS_USE:
            raise ValueError(f"members_use must be one of {MEMBERS_USE}, got {use.members_use!r}")
        if use.pessimism not in PESSIMISM:
            raise ValueError(f"pessimism must be one of {PESSIMISM}, got {use.pessimism!r}")
        if reward_range is not None and not reward_range[0] <= reward_range[1]:
            raise ValueError(
                f"reward_range must be (low, high) with low <= high, got {reward_range}"
            )
        self.ens, self.use, self.env = ens, use, env
        self.reward, self.generator = reward, generator
        self.report, self.val_idx, self.from_cache = report, val_idx, from_cache
        self.classifier = classifier  # termination=learned (None: env's bounds)
        self.seed = seed  # the model seed (the random actions of the K-step error metrics)
        self.reward_range = reward_range if reward == "learned" else None
        self.penalty = use.penalty if use.pessimism == "penalty" else 0.0
        one_step = {"mean": "mean", "random_step": "random_step", "random_rollout": "random_step"}
        select = "mean" if use.pessimism == "min_members" else one_step[use.members_use]
        self.step = self._step(select, self.penalty)
        self.mean = self._step("mean", 0.0)  # the ensemble's point prediction (error metrics)
        # The compiled rollouts and episodes (qmax.compiled.learned): every use, with the env's
        # known reward and termination where the model does not learn them
        known_ok = (reward == "learned" or env.jit_reward is not None) and (
            classifier is not None or env.jit_terminal is not None
        )
        self.episode_kernels = learned_kernels.AVAILABLE and known_ok
        self.kernels = self.episode_kernels
        # an actor's policy in the same kernels (a continuous action's grid view): a known
        # reward then needs the env's twin at a box action
        self.actor_kernels = self.kernels and (
            reward == "learned" or env.jit_box_reward is not None
        )
        self._compiled = learned_kernels.KernelModel(ens, classifier, reward)

    @property
    def deterministic(self) -> bool:
        """Whether the same policy from the same states gives the same numbers: the members'
        mean, or the minimum over every member's own rollout (no draws)."""
        return self.use.members_use == "mean" or self.use.pessimism == "min_members"

    @property
    def reward_max(self) -> float | None:
        """An upper bound of every reward of the rollouts, or None: the env's with a known
        reward; the data's maximum with a clipped learned reward (a penalty only lowers it)."""
        if self.reward == "known":
            return self.env.reward_max
        return None if self.reward_range is None else self.reward_range[1]

    def _step(self, select: str | int, penalty: float) -> StepModel:
        return StepModel(
            self.ens,
            self.env,
            select=select,
            reward=self.reward,
            penalty=penalty,
            generator=self.generator,
            terminal=self.classifier,
            reward_range=self.reward_range,
        )

    def __call__(self, s_t: torch.Tensor, a_t: torch.Tensor) -> Transition:
        return self.step(s_t, a_t)

    def quality_metrics(self, data: Transitions) -> dict[str, float]:
        """The once-per-run model metrics (:func:`quality_metrics`)."""
        return quality_metrics(self, data, self.seed)

    def iteration_metrics(
        self, net: QNetwork, data: Transitions, policy_value: float, horizon: int, gamma: float,
        backend: str,
    ) -> dict[str, float]:  # fmt: skip
        """The per-iteration checks against the true equations (:func:`iteration_metrics`)."""
        return iteration_metrics(self, net, data, policy_value, horizon, gamma, backend)

    def compiled_rollouts(
        self, net: QNetwork, s_0: torch.Tensor, horizon: int, gamma: float, floor=None
    ) -> torch.Tensor:
        """``V_MB^{greedy(net)}(s_0)`` in the compiled kernels (:mod:`qmax.compiled.learned`;
        only where :attr:`kernels`): what :meth:`rollout_values` computes, to rounding, with the
        same member draws. With ``floor`` (N,) and a reward bound (:attr:`reward_max`), a row
        whose value cannot exceed its floor may come back as ``-inf`` (max mode's early stop;
        not with a random member per step, whose draws follow the live rows)."""
        if not self.kernels:
            raise ValueError("this learned model's use has no compiled rollout")
        if self.use.members_use == "random_step" and self.use.pessimism != "min_members":
            # torch's loop and draws (StepModel's: a member per live row and step), each step
            # compiled: the greedy actions and the drawn members' step
            def step(s: torch.Tensor) -> Transition:
                draws = torch.randint(self.ens.members, (s.shape[0],), generator=self.generator)
                s_tp1, r_t, terminal_t = learned_kernels.step(
                    self._compiled, self.env, net, s, draws, penalty=self.penalty,
                    reward_range=self.reward_range,
                )  # fmt: skip
                return Transition(s_tp1=s_tp1, r_t=r_t, terminal_t=terminal_t)

            return rollout_values_of(step, s_0, horizon, gamma)

        def values(s: torch.Tensor, member: int | None, penalty: float, low) -> torch.Tensor:
            return learned_kernels.rollout_values(
                self._compiled, self.env, net, s, horizon, gamma, member=member,
                penalty=penalty, reward_range=self.reward_range, floor=low,
                reward_max=self.reward_max,
            )  # fmt: skip

        e_count = self.ens.members
        if self.use.pessimism == "min_members":  # a row below its floor on one member is below
            v = [values(s_0, e, 0.0, floor) for e in range(e_count)]
            return torch.stack(v).amin(0)
        if self.use.members_use == "random_rollout":  # the draws of rollout_values
            member = torch.randint(e_count, (s_0.shape[0],), generator=self.generator)
            v = torch.zeros(s_0.shape[0], dtype=torch.float64)
            for e in range(e_count):
                rows = (member == e).nonzero().squeeze(-1)
                if rows.numel():
                    low = None if floor is None else floor[rows]
                    v[rows] = values(s_0[rows], e, self.penalty, low)
            return v
        return values(s_0, None, self.penalty, floor)

    def compiled_episodes(
        self, net: QNetwork, starts: torch.Tensor, steps: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The episodes of ``greedy(net)`` on the ensemble mean (:attr:`mean`) from ``starts`` in
        the compiled kernel (:func:`qmax.compiled.learned.episode_lengths`; only where
        :attr:`episode_kernels`): the lengths and termination flags of
        :func:`qmax.method.evaluate.episode_lengths` on :attr:`mean`, to rounding."""
        if not self.episode_kernels:
            raise ValueError("this learned model's use has no compiled episodes")
        return learned_kernels.episode_lengths(self._compiled, self.env, net, starts, steps)

    def rollout_values(
        self, policy: Policy, s_0: torch.Tensor, horizon: int, gamma: float
    ) -> torch.Tensor:
        """``V_MB^pi(s_0)`` (N, d) -> (N,) on the learned model (Eq. 4 with ``M``, ``R`` learned).

        ``min_members``: ``min_e V_MB^pi(s_0; M_e)``; ``random_rollout``: row ``n`` rolls out on
        member ``e_n`` drawn once; else one rollout on :attr:`step`.
        """
        e_count = self.ens.members
        if self.use.pessimism == "min_members":
            v = [
                rollout_values(self._step(e, 0.0), policy, s_0, horizon, gamma)
                for e in range(e_count)
            ]
            return torch.stack(v).amin(0)
        if self.use.members_use == "random_rollout":
            member = torch.randint(e_count, (s_0.shape[0],), generator=self.generator)
            v = torch.zeros(s_0.shape[0], dtype=torch.float64)
            for e in range(e_count):
                rows = (member == e).nonzero().squeeze(-1)
                if rows.numel():
                    v[rows] = rollout_values(
                        self._step(e, self.penalty), policy, s_0[rows], horizon, gamma
                    )
            return v
        return rollout_values(self.step, policy, s_0, horizon, gamma)


def build(
    data: Transitions,
    dynamics,
    cache_dir: str | Path,
    generator: torch.Generator,
    env: Env,
) -> LearnedModel:
    """The learned model of the typed ``dynamics`` config, fitted on ``data`` (or from the cache);
    ``env`` supplies the known reward and termination applied to its predicted states."""
    fit, use = settings(dynamics, env.periodic)
    ens, report, val_idx, classifier, cached = load_or_fit(data, fit, cache_dir)
    clip = fit.reward == "learned" and use.reward_clip
    reward_range = (float(data.r_t.min()), float(data.r_t.max())) if clip else None
    return LearnedModel(
        ens,
        use,
        env,
        reward=fit.reward,
        generator=generator,
        seed=fit.seed,
        report=report,
        val_idx=val_idx,
        from_cache=cached,
        classifier=classifier,
        reward_range=reward_range,
    )
