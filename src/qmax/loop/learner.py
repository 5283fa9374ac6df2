"""The Q-networks of one run and their fits: ``Q_i`` (and ``Q^B`` with ``fqi.double``), the target
networks ``Q^-`` (``fqi.target_every > 1``), the distilled classifier ``C_i`` (``policy.distill``)
and the actor regressed onto its choices (``policy.actor``: :mod:`qmax.method.actor`), and the
last fitted networks whose mean is the policy (``network.average``: Q's, or the classifier's when
it is the policy). The loop holds one :class:`Learner`; this is its state."""

from __future__ import annotations

import dataclasses
import time

import torch

from qmax.loop.acting import ActingStates
from qmax.loop.modes import Bootstrap
from qmax.loop.rows import FitRows
from qmax.loop.settings import Settings
from qmax.loop.state import LoopState
from qmax.method import actor, distill, targets
from qmax.method.fit import FitResult, fit
from qmax.method.networks import QNetwork, average, inputs


class Learner:
    """The networks of a run, created from the run's ``generator`` in a fixed order (Q, then Q^B,
    then the classifier, then the actor)."""

    def __init__(
        self, s: Settings, fr: FitRows, state_dim: int, n_actions: int, generator,
        *, states: torch.Tensor | None = None, periodic: tuple[int, ...] = (),
    ):  # fmt: skip
        """``states`` (N, d), ``periodic``: the dataset's states and the env's periodic
        variables, for ``policy.actor`` (its features and their standardisation)."""
        self.s, self.fr, self.generator = s, fr, generator
        self.states, self.periodic = states, periodic
        self.shape = {
            "hidden": s.network.hidden, "activation": s.network.activation,
            "state_dim": state_dim, "n_actions": n_actions, "head": s.network.head,
        }  # fmt: skip
        self.double = s.fqi.double
        self.delayed = s.fqi.target_every > 1
        self.net = self.new_network()
        self.net_b = self.new_network() if self.double else None  # Q^B: its own initialisation
        self.distilled = s.policy.distill
        self.classifier = self.new_network() if self.distilled else None  # C: its own init
        # policy.actor: an actor regressed onto C's choices acts (its init after C's)
        self.actor = self.new_actor() if s.policy.actor else None
        self.actor_fit: distill.DistillResult | None = None  # the actor's last fit
        # Q^-: Q_i itself unless delayed; a delayed copy is overwritten at iteration 0, so its
        # initialisation draws nothing from the run's generator
        self.boot_a = self.spare() if self.delayed else None
        self.boot_b = self.spare() if self.delayed and self.double else None
        self.clip = targets.clip_bounds(fr.rows.r_t, s.gamma) if s.fqi.clip else None
        self.history: list[torch.Tensor] = []  # the last `average` fitted networks, oldest first

    def new_network(self) -> QNetwork:
        q = QNetwork(generator=self.generator, **self.shape)
        q.normalizer = self.fr.normalizer
        return q

    def new_actor(self) -> actor.Actor:
        """An actor of Q's hidden layers and activation on the dataset states' features."""
        sh = self.shape
        return actor.Actor(
            sh["hidden"], sh["activation"], self.generator,
            state_dim=sh["state_dim"], n_actions=sh["n_actions"], periodic=self.periodic,
            states=self.states,
        )  # fmt: skip

    def spare(self) -> QNetwork:
        """A network whose parameters are copied in (its initialisation draws nothing)."""
        q = QNetwork(generator=torch.Generator(), **self.shape)
        q.normalizer = self.fr.normalizer
        return q

    # -- the fit ------------------------------------------------------------------------------
    def _fit_one(self, q: QNetwork, y32: torch.Tensor) -> FitResult:
        f, fr = self.s.fit, self.fr
        return fit(
            q, fr.x_train, y32[fr.train], fr.x_val, y32[fr.val],
            lr=f.lr, betas=f.betas, eps=f.eps, batch_size=f.batch_size, patience=f.patience,
            max_epochs=f.max_epochs, generator=self.generator, backend=self.s.backend,
            cql_alpha=self.s.fqi.cql_alpha,
        )  # fmt: skip

    def fit_to(self, y: torch.Tensor) -> tuple[FitResult, float]:
        """Fit Q (and Q^B) to the targets ``y``; the result (Q's) and its wall seconds."""
        if not self.s.fit.warm_start:
            self.net = self.new_network()
            self.net_b = self.new_network() if self.double else None
        t0 = time.perf_counter()
        norm = self.fr.normalizer
        y32 = (y if norm is None else y / norm.out_scale).to(self.fr.x_train.dtype)
        result = self._fit_one(self.net, y32)
        if self.net_b is not None:
            self._fit_one(self.net_b, y32)
        if norm is not None:  # the fit's errors in the targets' own units
            s2 = norm.out_scale**2
            result = dataclasses.replace(
                result, train_mse=result.train_mse * s2, val_mse=result.val_mse * s2
            )
        if not self.distilled:
            self._remember(self.net)
        return result, time.perf_counter() - t0

    def fit_policy(
        self, y: torch.Tensor, acting: ActingStates | None = None
    ) -> tuple[distill.DistillResult, float]:
        """``policy.distill``: fit the classifier to the best actions of the all-action targets
        ``y`` (A N,) on the fit's split, and with ``policy.actor`` the actor to the classifier's
        choices there (:attr:`actor_fit`); the classifier's result and the wall seconds.
        ``acting`` (``policy.acting_states``): more states and their labels, in the training
        part of both fits (:mod:`qmax.loop.acting`)."""
        if not self.s.fit.warm_start:
            self.classifier = self.new_network()
            self.actor = self.new_actor() if self.actor is not None else None
        t0 = time.perf_counter()
        fr, n_a = self.fr, self.shape["n_actions"]
        labels = distill.best_actions(y, n_a)  # (N,)
        x_train = fr.x_train.view(n_a, -1, fr.x_train.shape[1])  # (A, train states, d + 1)
        x_val = fr.x_val.view(n_a, -1, fr.x_val.shape[1])
        train_states, val_states = self.split_states()
        labels_train = labels[train_states]
        if acting is not None:
            x_train = torch.cat((x_train, self.state_inputs(acting.states)), 1)
            labels_train = torch.cat((labels_train, acting.labels))
        result = distill.fit_classifier(
            self.classifier, x_train, labels_train, x_val, labels[val_states],
            **self._classifier_fit(self.generator),
        )  # fmt: skip
        if self.actor is not None:  # onto the classifier's choices at the same states
            flat = self.classifier.flat
            with torch.no_grad():
                chosen_train = distill.logits(self.classifier, flat, x_train).argmax(1)
                chosen_val = distill.logits(self.classifier, flat, x_val).argmax(1)
            features = self.actor.inputs(self.states)
            features_train = features[train_states]
            if acting is not None:
                features_train = torch.cat((features_train, self.actor.inputs(acting.states)))
            self.actor_fit = actor.fit_actor(
                self.actor, features_train, chosen_train, features[val_states],
                chosen_val, **self._classifier_fit(self.generator),
            )  # fmt: skip
        self._remember(self.classifier)
        return result, time.perf_counter() - t0

    def state_inputs(self, states: torch.Tensor) -> torch.Tensor:
        """The classifier's inputs ``[s, a]`` of every action of ``states`` (M, d), normalised
        as the fit's: (A, M, d + 1) float32."""
        n_a, m = self.shape["n_actions"], len(states)
        x = inputs(states.repeat(n_a, 1), torch.arange(n_a).repeat_interleave(m))
        if self.fr.normalizer is not None:
            x = self.fr.normalizer.inputs(x)
        return x.view(n_a, m, -1)

    def cloned_policy(self, s_t: torch.Tensor, a_t: torch.Tensor, stream: torch.Generator):
        """``targets.cloned_policy``: a classifier of Q's shape fitted to the logged actions
        ``a_t`` of the dataset's states ``s_t`` on the fit's split, with the distilled policy's
        settings; its initialisation and mini-batches from ``stream`` (not the run's)."""
        net = QNetwork(generator=stream, **self.shape)
        net.normalizer = self.fr.normalizer
        train_states, val_states = self.split_states()
        distill.clone_logged_actions(
            net, s_t, a_t, train_states, val_states, self.shape["n_actions"],
            **self._classifier_fit(stream),
        )  # fmt: skip
        return net

    def split_states(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The fit's split as dataset states: its rows, or with all-action rows the first action's
        rows of each part, which are its states' indices (:func:`qmax.loop.rows.state_rows`)."""
        per = self.shape["n_actions"] if self.s.all_actions else 1
        return self.fr.train[: len(self.fr.train) // per], self.fr.val[: len(self.fr.val) // per]

    def _classifier_fit(self, generator: torch.Generator) -> dict:
        """The fit settings of a classifier (:func:`qmax.method.distill.fit_classifier`)."""
        f = self.s.fit
        return dict(lr=f.lr, betas=f.betas, eps=f.eps, batch_size=f.batch_size,
                    patience=self.s.policy.patience, max_epochs=f.max_epochs, generator=generator)  # fmt: skip

    def _remember(self, acting: QNetwork) -> None:
        """Keep the acting network's parameters for ``network.average``."""
        if self.s.network.average > 1:
            self.history.append(acting.flat.clone())
            del self.history[: -self.s.network.average]

    # -- the policy and the bootstrap -----------------------------------------------------------
    def policy(self) -> QNetwork:
        """pi_i's network: Q_i (or the classifier C_i with ``policy.distill``; with
        ``policy.actor`` the actor), or the mean of the last n of them
        (``network.average = n``)."""
        if self.actor is not None:
            return self.actor
        if self.s.network.average == 1:
            return self.classifier if self.distilled else self.net
        members = []
        for flat in self.history:
            q = self.spare()
            q.flat.copy_(flat)
            members.append(q)
        return average(members)

    def bootstrap(self, i: int) -> Bootstrap:
        """Iteration ``i``'s ``Q^-`` (refreshing a target network when it is due)."""
        if self.delayed and targets.target_network_due(i, self.s.fqi.target_every):
            self.boot_a.flat.copy_(self.net.flat)  # the target network Q^- <- Q_i
            if self.double:
                self.boot_b.flat.copy_(self.net_b.flat)
        return Bootstrap(
            a=self.boot_a if self.delayed else self.net,
            b=(self.boot_b if self.delayed else self.net_b) if self.double else None,
            clip=self.clip,
            running_max=self.s.fqi.running_max,
        )

    # -- resume -----------------------------------------------------------------------------------
    def restore(self, state: LoopState) -> None:
        """The networks of ``state`` (the run's generator is restored by the loop)."""
        self.net.flat.copy_(state.q_flat)
        if self.net_b is not None:
            self.net_b.flat.copy_(state.q_b_flat)
        if self.delayed:
            self.boot_a.flat.copy_(state.boot_flat)
            if self.double:
                self.boot_b.flat.copy_(state.boot_b_flat)
        if self.classifier is not None:
            self.classifier.flat.copy_(state.policy_flat)
        if self.actor is not None:
            self.actor.flat.copy_(state.actor_flat)
            self.actor_fit = distill.DistillResult(**state.actor_fit)
        self.history = list(state.history or [])

    def saved(self) -> dict:
        """The networks' part of a :class:`LoopState`."""
        return {
            "q_flat": self.net.flat.clone(),
            "q_b_flat": None if self.net_b is None else self.net_b.flat.clone(),
            "boot_flat": self.boot_a.flat.clone() if self.delayed else None,
            "boot_b_flat": self.boot_b.flat.clone() if self.delayed and self.double else None,
            "history": list(self.history) if self.s.network.average > 1 else None,
            "policy_flat": None if self.classifier is None else self.classifier.flat.clone(),
            "actor_flat": None if self.actor is None else self.actor.flat.clone(),
            "actor_fit": None if self.actor_fit is None else dataclasses.asdict(self.actor_fit),
        }
