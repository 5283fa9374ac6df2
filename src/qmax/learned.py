"""Learned transition and reward models: an ensemble of MLPs fitted to the offline dataset alone.

The ensemble has ``E`` members; member ``e`` predicts the state change
``delta_e(s_t, a_t) ~ s_tp1 - s_t`` (and, with ``reward=learned``, the reward ``r_t``) from the
input ``[s_t, a_t]``. Inputs and outputs are standardised with the mean and standard deviation of
the model's training part: ``z = (y - mu_y) / sigma_y``. Every member is the MLP
``h_{l+1} = act(h_l W_l + b_l)`` (no activation on the last layer), trained by Adam on the MSE of
the standardised outputs, each with its own initialisation and mini-batch order, on one seeded
train/validation split (``dynamics.seed``, not the run seed: a sweep over run seeds reuses one
fitted model), with early stopping per member (the best-validation parameters are restored). All
members train at once as one batched network (``torch.baddbmm`` over the member dimension); Adam
is element-wise, so this is exactly ``E`` independent fits.

As a rollout model (``model(s_t, a_t) -> Transition``, the interface of :mod:`qmax.rollout`):

* next state ``s_tp1 = s_t + delta``, with ``delta`` from the members as ``members_use`` says:
  ``mean`` (the ensemble mean), ``random_step`` (a random member per row and step),
  ``random_rollout`` (a random member per rollout row, fixed for its whole rollout);
* reward and termination: ``reward=known`` applies the known formula
  (the environment's ``reward``) to the predicted ``s_tp1``; ``reward=learned`` uses the
  ensemble's reward output (mean, or the chosen member's). ``termination=known`` applies the
  known bounds (the environment's ``terminal``) to the predicted ``s_tp1``;
  ``termination=learned`` a classifier on it: ``p(terminal | s) = sigmoid(f(z_s))``, an MLP
  ``f`` (the members' hidden sizes and activation) on the standardised state, fitted by Adam on
  the binary cross-entropy of the logged ``(s_tp1, terminal_t)`` of the same training part, with
  early stopping on the validation part; ``s`` is terminal when ``p > 1/2`` (``f(z_s) > 0``).
  With neither known (``env=none``) the model needs no environment equations at all;
* pessimism: ``penalty`` subtracts ``c * u`` from every reward, with the disagreement
  ``u = mean_j std_e(z_e,j)``: the members' standard deviation of the standardised predicted
  state change, averaged over the d state variables; ``min_members`` makes the value of a rollout
  ``min_e V_MB^{pi}(s; M_e)``, the minimum over the ``E`` rollouts of the members (``members_use``
  is then not used in rollouts; one-step calls use the mean). ``none``: neither.

The fitted ensemble is cached on disk: a ``.pt`` file (loaded with ``weights_only=True``) and a
``.json`` beside it with the metadata and the file's SHA-256, keyed by a hash of the dataset's
contents and the model settings (the seed included). A cache that does not match, cannot be read
or fails its checksum is rebuilt, and the log says why.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from qmax import activations, backends, cache, choices, learned_kernels, user_data
from qmax.data import Transitions
from qmax.envs import Env, EquationsModel, Transition
from qmax.fit import split_indices
from qmax.networks import QNetwork, linear_init
from qmax.optim import TORCH_BETAS, TORCH_EPS, Adam, early_stopping
from qmax.rollout import Policy, rollout_values, rollout_values_of

log = logging.getLogger(__name__)

CACHE_FORMAT = 1
DTYPE = torch.float32  # network arithmetic; states and rewards stay float64
ACTIVATIONS = activations.MODEL  # dynamics.activation: name -> activations.Activation
REWARDS = choices.MODEL_REWARDS  # the config's choices (qmax.choices), named here as this module's
TERMINATIONS = choices.MODEL_TERMINATIONS
MEMBERS_USE = choices.MEMBERS_USE
PESSIMISM = choices.PESSIMISM
CHUNK = 2048  # rows per pass of the torch step (StepModel)


# -- settings (filled once from the config) -----------------------------------------------------
@dataclass(frozen=True)
class EnsembleSettings:
    """What the fitted ensemble depends on (all of it is in the cache key)."""

    members: int
    hidden: tuple[int, ...]
    activation: str
    lr: float
    batch_size: int
    max_epochs: int
    patience: int
    val_fraction: float
    reward: str  # known | learned: does the ensemble also predict r_t
    termination: str  # known | learned: is a termination classifier fitted too
    seed: int  # the model's split, initialisation and mini-batch order


@dataclass(frozen=True)
class UseSettings:
    """How the fitted ensemble is used in rollouts (not part of the cache key)."""

    members_use: str  # mean | random_step | random_rollout
    pessimism: str  # none | min_members | penalty
    penalty: float  # c of pessimism=penalty
    error_horizon: int  # K of the open-loop K-step error metrics
    reward_clip: bool = True  # a learned reward clipped to the data's reward range


def settings(d) -> tuple[EnsembleSettings, UseSettings]:
    """The learned model's settings from the typed ``dynamics`` config
    (:class:`qmax.config.DynamicsConfig`): what the cache key covers, and how it is used."""
    fit = EnsembleSettings(
        members=d.members,
        hidden=tuple(d.hidden),
        activation=str(d.activation),
        lr=d.lr,
        batch_size=d.batch_size,
        max_epochs=d.max_epochs,
        patience=d.patience,
        val_fraction=d.val_fraction,
        reward=str(d.reward),
        termination=str(d.termination),
        seed=d.seed,
    )
    use = UseSettings(
        members_use=str(d.members_use),
        pessimism=str(d.pessimism),
        penalty=d.penalty,
        error_horizon=d.error_horizon,
        reward_clip=bool(d.reward_clip),
    )
    return fit, use


# -- the batched ensemble -----------------------------------------------------------------------
@dataclass(frozen=True)
class Normaliser:
    """Standardisation of inputs ``[s, a]`` and outputs ``[delta (, r)]``, from the training part."""

    x_mean: torch.Tensor  # (d + 1,) float64
    x_std: torch.Tensor  # (d + 1,)
    y_mean: torch.Tensor  # (out,) float64
    y_std: torch.Tensor  # (out,)


class Ensemble:
    """``E`` MLPs as one batched network: ``W_l`` (E, in, out), ``b_l`` (E, 1, out), float32."""

    def __init__(
        self,
        weights: list[torch.Tensor],
        biases: list[torch.Tensor],
        activation: str,
        norm: Normaliser,
    ):
        self.weights, self.biases = weights, biases
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {list(ACTIVATIONS)}, got {activation!r}")
        self.activation = activation
        self.norm = norm
        self.members = weights[0].shape[0]
        self.outputs = weights[-1].shape[-1]

    @staticmethod
    def init(
        members: int, sizes: tuple[int, ...], generator: torch.Generator
    ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """nn.Linear's initialisation, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), for every member
        (:func:`qmax.networks.linear_init`: each layer's weights, then its biases)."""
        weights, biases = [], []
        for i, o in zip(sizes[:-1], sizes[1:], strict=True):
            weights.append(linear_init((members, i, o), i, generator).to(DTYPE))
            biases.append(linear_init((members, 1, o), i, generator).to(DTYPE))
        return weights, biases

    def forward(
        self,
        z_x: torch.Tensor,
        weights: list[torch.Tensor] | None = None,
        biases: list[torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Standardised outputs for standardised inputs: (N, 5) or (E', N, 5) -> (E', N, out).

        ``weights``/``biases`` default to all members; pass a member slice to evaluate fewer.
        """
        weights = self.weights if weights is None else weights
        biases = self.biases if biases is None else biases
        e = weights[0].shape[0]
        # A contiguous copy: baddbmm on a stride-0 expanded input is several times slower.
        h = z_x.expand(e, *z_x.shape).contiguous() if z_x.dim() == 2 else z_x
        last = len(weights) - 1
        for layer, (w, b) in enumerate(zip(weights, biases, strict=True)):
            h = torch.baddbmm(b, h, w)
            if layer < last:
                h = activations.apply(h, self.activation)
        return h

    def member(self, e: int) -> Ensemble:
        """Member ``e`` alone, as a one-member ensemble (the same normaliser)."""
        sl = slice(e, e + 1)
        return Ensemble(
            [w[sl] for w in self.weights], [b[sl] for b in self.biases], self.activation, self.norm
        )

    def standardise_inputs(self, s_t: torch.Tensor, a_t: torch.Tensor) -> torch.Tensor:
        """``z_x = ([s_t, a_t] - mu_x) / sigma_x``: (N, 4), (N,) -> (N, 5) float32."""
        x = torch.cat((s_t, a_t.to(s_t.dtype).unsqueeze(-1)), dim=-1)
        return ((x - self.norm.x_mean) / self.norm.x_std).to(DTYPE)

    def predict_z(
        self, s_t: torch.Tensor, a_t: torch.Tensor, member: int | None = None
    ) -> torch.Tensor:
        """Standardised outputs of all members (E, N, out), or of one member (1, N, out)."""
        z_x = self.standardise_inputs(s_t, a_t)
        if member is None:
            return self.forward(z_x)
        sl = slice(member, member + 1)
        return self.forward(z_x, [w[sl] for w in self.weights], [b[sl] for b in self.biases])

    def unstandardise(self, z_y: torch.Tensor) -> torch.Tensor:
        """``y = mu_y + sigma_y z_y``: (..., out) float32 -> float64."""
        return z_y.double() * self.norm.y_std + self.norm.y_mean

    def state(self) -> dict:
        """Plain tensors and lists, for ``torch.save`` / ``torch.load(weights_only=True)``."""
        return {
            "weights": [w.detach().clone() for w in self.weights],
            "biases": [b.detach().clone() for b in self.biases],
            "activation": self.activation,
            "norm": asdict(self.norm),
        }

    @classmethod
    def from_state(cls, state: dict) -> Ensemble:
        return cls(
            state["weights"], state["biases"], state["activation"], Normaliser(**state["norm"])
        )


# -- fitting ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FitReport:
    """How the ensemble's fit went (per member where it says so)."""

    val_mse: list[float]  # per member: best validation MSE of the standardised outputs
    best_epoch: list[int]  # per member: epoch of the restored parameters (0: initialisation)
    epochs: int  # epochs run (until every member stopped, or the cap)
    seconds: float  # wall time of the fit


def _targets(data: Transitions, reward: str) -> torch.Tensor:
    """What the ensemble predicts: ``delta = s_tp1 - s_t`` (N, d), with ``r_t`` appended if learned."""
    delta = data.s_tp1 - data.s_t
    return torch.cat((delta, data.r_t.unsqueeze(-1)), dim=-1) if reward == "learned" else delta


def _mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Each member's mean squared error: (E, n, out), (E, n, out) -> (E,)."""
    return (pred - target).square().mean(dim=(1, 2))


def _bce(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Each member's mean binary cross-entropy of ``sigmoid(logits)`` against 0/1 targets: (E,)."""
    loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, target, reduction="none")
    return loss.mean(dim=(1, 2))


def _train(
    ens: Ensemble,
    zx_tr: torch.Tensor,
    zy_tr: torch.Tensor,
    zx_val: torch.Tensor,
    zy_val: torch.Tensor,
    fit: EnsembleSettings,
    generator: torch.Generator,
    loss_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
) -> tuple[Ensemble, torch.Tensor, torch.Tensor, int]:
    """Adam on ``sum_e loss_fn(member e)`` over mini-batches, every member in its own order; a
    member stops when its validation loss has not improved for ``patience`` epochs (its best
    parameters are kept); the fit ends when all have stopped (:func:`qmax.optim.early_stopping`).
    Adam is :class:`qmax.optim.Adam` with ``torch.optim.Adam``'s default betas and eps. Returns
    the best members, their validation losses (E,), best epochs (E,) and the epochs run."""
    params = [*ens.weights, *ens.biases]
    for p in params:
        p.requires_grad_(True)
    adam = Adam(params, lr=fit.lr, betas=TORCH_BETAS, eps=TORCH_EPS)
    e = ens.members
    n = zx_tr.shape[0]

    def val_loss() -> torch.Tensor:
        with torch.no_grad():
            return loss_fn(ens.forward(zx_val), zy_val.expand(e, *zy_val.shape))  # (E,)

    def epoch() -> None:
        perm = torch.rand((e, n), generator=generator).argsort(dim=1)  # (E, n): own order each
        xs, ys = zx_tr[perm], zy_tr[perm]  # (E, n, in), (E, n, out)
        for j in range(0, n, fit.batch_size):
            pred = ens.forward(xs[:, j : j + fit.batch_size])
            # Sum over members of each member's mean loss: the members' gradients are independent.
            loss = loss_fn(pred, ys[:, j : j + fit.batch_size]).sum()
            for p in params:
                p.grad = None
            loss.backward()
            with torch.no_grad():
                adam.step([p.grad for p in params])

    stopped = early_stopping(
        params, epoch, val_loss, patience=fit.patience, max_epochs=fit.max_epochs
    )
    nw = len(ens.weights)
    fitted = Ensemble(stopped.best[:nw], stopped.best[nw:], ens.activation, ens.norm)
    return fitted, stopped.best_val, stopped.best_epoch, stopped.epochs


def fit_ensemble(
    data: Transitions, fit: EnsembleSettings
) -> tuple[Ensemble, FitReport, torch.Tensor, TerminationClassifier | None]:
    """Fit the ensemble to ``data``; returns it, its report, the validation indices (N_val,) and,
    with ``termination=learned``, the termination classifier (fitted after the members, on the
    same split, from the same generator).

    All members see the same training part; member ``e`` draws its own initialisation and its own
    permutation every epoch (:func:`_train`).
    """
    t0 = time.perf_counter()
    generator = torch.Generator().manual_seed(fit.seed)
    train_idx, val_idx = split_indices(len(data), fit.val_fraction, generator)
    x = torch.cat((data.s_t, data.a_t.double().unsqueeze(-1)), dim=-1)  # (N, d + 1) float64
    y = _targets(data, fit.reward)  # (N, out) float64
    x_tr, y_tr = x[train_idx], y[train_idx]
    norm = Normaliser(
        x_mean=x_tr.mean(0),
        x_std=x_tr.std(0).clamp_min(1e-12),
        y_mean=y_tr.mean(0),
        y_std=y_tr.std(0).clamp_min(1e-12),
    )
    z_x = ((x - norm.x_mean) / norm.x_std).to(DTYPE)
    z_y = ((y - norm.y_mean) / norm.y_std).to(DTYPE)
    zx_tr, zy_tr, zx_val, zy_val = z_x[train_idx], z_y[train_idx], z_x[val_idx], z_y[val_idx]

    e = fit.members
    sizes = (x.shape[1], *fit.hidden, y.shape[1])
    weights, biases = Ensemble.init(e, sizes, generator)
    ens = Ensemble(weights, biases, fit.activation, norm)
    fitted, best_val, best_epoch, epoch = _train(
        ens, zx_tr, zy_tr, zx_val, zy_val, fit, generator, _mse
    )
    classifier = (
        fit_termination(data, fit, train_idx, val_idx, generator)
        if fit.termination == "learned"
        else None
    )
    report = FitReport(
        val_mse=best_val.tolist(),
        best_epoch=best_epoch.tolist(),
        epochs=epoch,
        seconds=time.perf_counter() - t0,
    )
    log.info(
        "learned model: %d members fitted in %.1fs, %d epochs, val MSE (standardised) %s",
        e, report.seconds, epoch, " ".join(f"{v:.2e}" for v in report.val_mse),
    )  # fmt: skip
    return fitted, report, val_idx, classifier


# -- the termination classifier -----------------------------------------------------------------
class TerminationClassifier:
    """``terminal(s) = f(z_s) > 0`` with ``z_s = (s - mu_s) / sigma_s``: the MLP ``f`` is a
    one-member :class:`Ensemble` with one output, the logit of ``p(terminal | s)``."""

    def __init__(self, net: Ensemble):
        self.net = net

    def logits(self, s: torch.Tensor) -> torch.Tensor:
        """``f(z_s)``: (N, d) float64 -> (N,) float32."""
        z = ((s - self.net.norm.x_mean) / self.net.norm.x_std).to(DTYPE)
        return self.net.forward(z)[0, :, 0]

    def __call__(self, s: torch.Tensor) -> torch.Tensor:
        """Whether each state is terminal (``p > 1/2``): (N, d) -> (N,) bool."""
        return self.logits(s) > 0

    def state(self) -> dict:
        return self.net.state()

    @classmethod
    def from_state(cls, state: dict) -> TerminationClassifier:
        return cls(Ensemble.from_state(state))


def fit_termination(
    data: Transitions,
    fit: EnsembleSettings,
    train_idx: torch.Tensor,
    val_idx: torch.Tensor,
    generator: torch.Generator,
) -> TerminationClassifier:
    """The termination classifier on the logged ``(s_tp1, terminal_t)``: the model's split and
    settings (hidden sizes, activation, learning rate, batch size, patience), the binary
    cross-entropy as the loss, inputs standardised on the training part."""
    s = data.s_tp1
    label = data.terminal_t.to(DTYPE).unsqueeze(-1)  # (N, 1) in {0, 1}
    s_tr = s[train_idx]
    one = torch.ones(1, dtype=torch.float64)
    norm = Normaliser(
        x_mean=s_tr.mean(0), x_std=s_tr.std(0).clamp_min(1e-12), y_mean=one * 0, y_std=one
    )
    z = ((s - norm.x_mean) / norm.x_std).to(DTYPE)
    weights, biases = Ensemble.init(1, (s.shape[1], *fit.hidden, 1), generator)
    net = Ensemble(weights, biases, fit.activation, norm)
    fitted, best_val, _, epochs = _train(
        net, z[train_idx], label[train_idx], z[val_idx], label[val_idx], fit, generator, _bce
    )
    log.info(
        "learned model: termination classifier fitted, %d epochs, val cross-entropy %.3e",
        epochs, float(best_val[0]),
    )  # fmt: skip
    return TerminationClassifier(fitted)


# -- the on-disk cache --------------------------------------------------------------------------
def dataset_digest(data: Transitions) -> str:
    """SHA-256 of the dataset's arrays: the cache key depends on the data, not only its name.
    :func:`qmax.user_data.digest` of the required arrays, without their names (the cache key's
    bytes since caches were first written: a named digest would invalidate them)."""
    return user_data.digest(data, user_data.REQUIRED, named=False)


def cache_metadata(data: Transitions, fit: EnsembleSettings) -> dict:
    """What a cached model must have been built from to be used for this request."""
    return {
        "format": CACHE_FORMAT,
        "model": "ensemble of MLPs predicting s_tp1 - s_t (and r_t if reward=learned)",
        "dataset_sha256": dataset_digest(data),
        "dataset_size": len(data),
        "settings": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(fit).items()},
    }


def cache_paths(cache_dir: str | Path, metadata: dict) -> tuple[Path, Path]:
    key = hashlib.sha256(json.dumps(metadata, sort_keys=True).encode()).hexdigest()[:16]
    stem = Path(cache_dir) / f"learned_model_{key}"
    return stem.with_suffix(".pt"), stem.with_suffix(".json")


def load_or_fit(
    data: Transitions, fit: EnsembleSettings, cache_dir: str | Path
) -> tuple[Ensemble, FitReport, torch.Tensor, TerminationClassifier | None, bool]:
    """The fitted ensemble for ``(data, fit)``: from the cache when valid, else fitted and cached.

    Returns ``(ensemble, report, val_idx, classifier, from_cache)`` (``classifier``: with
    ``termination=learned``, else None).
    """
    expected = cache_metadata(data, fit)
    pt, meta_path = cache_paths(cache_dir, expected)
    problem = cache.problem(pt, meta_path, expected)
    if problem is None:
        try:
            saved = torch.load(pt, weights_only=True)
            ens = Ensemble.from_state(saved["ensemble"])
            term = saved.get("termination")
            classifier = None if term is None else TerminationClassifier.from_state(term)
            if (classifier is not None) != (fit.termination == "learned"):
                raise ValueError("the termination classifier does not match the settings")
            if ens.members == fit.members:
                log.info("learned model: using cache %s", pt)
                report = FitReport(**saved["report"])
                return ens, report, saved["val_idx"], classifier, True
            problem = f"cache holds {ens.members} members, not {fit.members}"
        except Exception as err:  # any unreadable content means: rebuild
            problem = f"cache {pt} is unreadable ({type(err).__name__}: {err})"
    if problem != cache.NO_CACHE:
        log.warning("learned model: rebuilding %s because %s", pt, problem)
    ens, report, val_idx, classifier = fit_ensemble(data, fit)
    obj = {"ensemble": ens.state(), "report": asdict(report), "val_idx": val_idx}
    if classifier is not None:
        obj["termination"] = classifier.state()
    cache.write(pt, meta_path, expected, lambda tmp: torch.save(obj, tmp))
    return ens, report, val_idx, classifier, False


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
        s_tp1 = s_t + y[:, :d]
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
        # The compiled rollouts and episodes (qmax.learned_kernels): every use, with the env's
        # known reward and termination where the model does not learn them
        known_ok = (reward == "learned" or env.jit_reward is not None) and (
            classifier is not None or env.jit_terminal is not None
        )
        self.episode_kernels = learned_kernels.AVAILABLE and known_ok
        self.kernels = self.episode_kernels
        self._compiled = learned_kernels.KernelModel(ens, classifier, reward)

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
        """``V_MB^{greedy(net)}(s_0)`` in the compiled kernels (:mod:`qmax.learned_kernels`;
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
        the compiled kernel (:func:`qmax.learned_kernels.episode_lengths`; only where
        :attr:`episode_kernels`): the lengths and termination flags of
        :func:`qmax.evaluate.episode_lengths` on :attr:`mean`, to rounding."""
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
    fit, use = settings(dynamics)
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


# -- model quality ------------------------------------------------------------------------------
def one_step_errors(model: LearnedModel, data: Transitions) -> dict[str, float]:
    """One-step error of the ensemble mean on ``data`` (e.g. the model's validation part).

    Per state variable ``j``: ``model_val_rmse_j = sqrt(mean((s_hat_tp1,j - s_tp1,j)^2))`` and
    ``model_val_nmse_j = mean(err^2) / var(s_tp1,j - s_t,j)``, the share of the variance of the
    state change that the model does not explain; with a learned reward also ``_r``.
    """
    tr = model.mean(data.s_t, data.a_t)
    err = tr.s_tp1 - data.s_tp1  # (N, d)
    var = (data.s_tp1 - data.s_t).var(0)
    out = {}
    for j, name in enumerate(model.env.state_names):
        mse = float(err[:, j].square().mean())
        out[f"model_val_rmse_{name}"] = math.sqrt(mse)
        out[f"model_val_nmse_{name}"] = mse / float(var[j])
    if model.reward == "learned":
        r_err = tr.r_t - data.r_t
        out["model_val_rmse_r"] = float(r_err.square().mean().sqrt())
        out["model_val_nmse_r"] = float(r_err.square().mean() / data.r_t.var())
    if model.classifier is not None:
        out.update(termination_errors(model.classifier, data))
    return out


def termination_errors(classifier: TerminationClassifier, data: Transitions) -> dict[str, float]:
    """The classifier on the logged next states ``data.s_tp1`` (e.g. the validation part):
    ``model_val_terminal_accuracy`` (share classified right), ``model_val_terminal_recall``
    (share of the terminal ones found; NaN without any) and ``model_val_terminal_false_rate``
    (share of the non-terminal ones called terminal)."""
    pred, true = classifier(data.s_tp1), data.terminal_t
    pos, neg = int(true.sum()), int((~true).sum())
    return {
        "model_val_terminal_accuracy": float((pred == true).double().mean()),
        "model_val_terminal_recall": float((pred & true).sum()) / pos if pos else math.nan,
        "model_val_terminal_false_rate": float((pred & ~true).sum()) / neg if neg else math.nan,
    }


def open_loop_errors(
    model: Callable[[torch.Tensor, torch.Tensor], Transition],
    env: Env,
    s_0: torch.Tensor,
    horizon: int,
    actions: Callable[[torch.Tensor], torch.Tensor],
) -> tuple[torch.Tensor, float]:
    """Open-loop ``K``-step error of ``model`` against ``env``'s true equations.

    From ``s_0`` (N, d), the true trajectory runs ``s_{k+1} = step(s_k, a_k)`` with
    ``a_k = actions(s_k)`` chosen on the *true* states, and the model runs
    ``s_hat_{k+1} = M(s_hat_k, a_k)`` on the same actions, never corrected. Returns the RMSE per
    state variable of ``s_hat_K - s_K`` (d,) over the rows whose true trajectory stayed
    non-terminal through step ``K - 1`` (a rollout would have stopped the others), and the
    fraction of rows counted.
    """
    s_true = s_hat = s_0
    counted = torch.ones(s_0.shape[0], dtype=torch.bool)
    for k in range(horizon):
        a = actions(s_true)
        s_true = env.step(s_true, a)
        s_hat = model(s_hat, a).s_tp1
        if k < horizon - 1:
            counted &= ~env.terminal(s_true)
    err = (s_hat - s_true)[counted]
    rmse = err.square().mean(0).sqrt() if len(err) else torch.full((env.state_dim,), math.nan)
    return rmse, float(counted.double().mean())


def _kstep_metrics(
    prefix: str, rmse: torch.Tensor, counted: float, names: tuple[str, ...]
) -> dict[str, float]:
    out = {f"{prefix}_rmse_{name}": float(rmse[j]) for j, name in enumerate(names)}
    out[f"{prefix}_counted"] = counted
    return out


def quality_metrics(model: LearnedModel, data: Transitions, seed: int) -> dict[str, float]:
    """The once-per-run model metrics: fit report, one-step and random-action K-step errors.

    The start states of the K-step errors are the model's held-out (validation) states; random
    actions come from a generator seeded with ``seed``.
    """
    held_out = data.subset(model.val_idx)
    out = one_step_errors(model, held_out)
    generator = torch.Generator().manual_seed(seed)

    def random_actions(s: torch.Tensor) -> torch.Tensor:
        return torch.randint(model.env.n_actions, (s.shape[0],), generator=generator)

    if model.env.equations:  # the K-step errors need the true equations
        rmse, counted = open_loop_errors(
            model.mean, model.env, held_out.s_t, model.use.error_horizon, random_actions
        )
        out.update(_kstep_metrics("model_kstep_random", rmse, counted, model.env.state_names))
    report = model.report
    out.update(
        {
            "model_fit_val_mse": sum(report.val_mse) / len(report.val_mse),
            "model_fit_epochs": float(report.epochs),
            "model_fit_best_epoch": sum(report.best_epoch) / len(report.best_epoch),
            "model_fit_s": report.seconds,
            "model_from_cache": float(model.from_cache),
        }
    )
    return out


def iteration_metrics(
    model: LearnedModel,
    net: QNetwork,
    data: Transitions,
    policy_value: float,
    horizon: int,
    gamma: float,
    backend: str,
) -> dict[str, float]:
    """Per-iteration metrics of a learned-model run about ``pi_i = greedy(net)``.

    ``policy_value_true``: the policy value of ``pi_i`` with rollouts on the true equations (same
    states, horizon and gamma); ``policy_value_gap = policy_value - policy_value_true``; the
    open-loop K-step error of the ensemble mean under the greedy actions of ``pi_i``. Without
    equations (``env=none``) there is nothing to compare with: ``{}``.
    """
    t0 = time.perf_counter()
    env = model.env
    if not env.equations:
        return {}
    true_value = backends.policy_value(EquationsModel(env), net, data, horizon, gamma, backend)
    held_out = data.subset(model.val_idx)
    rmse, counted = open_loop_errors(
        model.mean, env, held_out.s_t, model.use.error_horizon, net.greedy
    )
    out = {
        "policy_value_true": true_value,
        "policy_value_gap": policy_value - true_value,
        **_kstep_metrics("model_kstep_greedy", rmse, counted, env.state_names),
    }
    out["time_model_check_s"] = time.perf_counter() - t0
    return out
