"""Fitting the ensemble and the termination classifier (Adam, early stopping per member), and the
checked on-disk cache of a fitted model."""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from qmax.data import Transitions, cache, user_data
from qmax.method.fit import split_indices
from qmax.method.optim import TORCH_BETAS, TORCH_EPS, Adam, early_stopping
from qmax.models.learned import angles
from qmax.models.learned.ensemble import Ensemble, Normaliser, TerminationClassifier
from qmax.models.learned.settings import CACHE_FORMAT, DTYPE, EnsembleSettings

log = logging.getLogger(__name__)


# -- fitting ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FitReport:
    """How the ensemble's fit went (per member where it says so)."""

    val_mse: list[float]  # per member: best validation MSE of the standardised outputs
    best_epoch: list[int]  # per member: epoch of the restored parameters (0: initialisation)
    epochs: int  # epochs run (until every member stopped, or the cap)
    seconds: float  # wall time of the fit


def _targets(data: Transitions, reward: str, periodic: tuple[int, ...] = ()) -> torch.Tensor:
    """What the ensemble predicts: ``delta = s_tp1 - s_t`` (N, d), its periodic columns wrapped
    (:mod:`.angles`), with ``r_t`` appended if learned."""
    delta = angles.wrapped_change(data.s_t, data.s_tp1, periodic)
    return torch.cat((delta, data.r_t.unsqueeze(-1)), dim=-1) if reward == "learned" else delta


def _mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Each member's mean squared error: (E, n, out), (E, n, out) -> (E,)."""
    return (pred - target).square().mean(dim=(1, 2))


# the soft bounds of a probabilistic member's log-variance (mbrl-lib's defaults, fixed)
MIN_LOGVAR, MAX_LOGVAR = -10.0, 0.5


def bounded_logvar(raw: torch.Tensor) -> torch.Tensor:
    """A member's raw log-variance output softly bounded into ``[MIN_LOGVAR, MAX_LOGVAR]``:
    ``lv = MAX - softplus(MAX - raw)``, then ``MIN + softplus(lv - MIN)`` (PETS, mbrl-lib)."""
    sp = torch.nn.functional.softplus
    lv = MAX_LOGVAR - sp(MAX_LOGVAR - raw)
    return MIN_LOGVAR + sp(lv - MIN_LOGVAR)


def _gaussian_nll(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Each member's mean Gaussian negative log-likelihood (without the constant) of standardised
    targets under its predicted mean ``mu`` and log-variance ``lv`` (``pred`` = [mu, raw lv]):
    ``mean 0.5 ((y - mu)^2 exp(-lv) + lv)``: (E, n, 2 out), (E, n, out) -> (E,)."""
    out = target.shape[-1]
    mu, lv = pred[..., :out], bounded_logvar(pred[..., out:])
    return (0.5 * ((target - mu).square() * torch.exp(-lv) + lv)).mean(dim=(1, 2))


def _mean_mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """:func:`_mse` of the predicted means of probabilistic members (``pred`` = [mu, raw lv])."""
    return _mse(pred[..., : target.shape[-1]], target)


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
    val_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
) -> tuple[Ensemble, torch.Tensor, torch.Tensor, int]:
    """Adam on ``sum_e loss_fn(member e)`` over mini-batches, every member in its own order; a
    member stops when its validation loss has not improved for ``patience`` epochs (its best
    parameters are kept); the fit ends when all have stopped (:func:`qmax.method.optim.early_stopping`).
    Adam is :class:`qmax.method.optim.Adam` with ``torch.optim.Adam``'s default betas and eps. Returns
    the best members, their validation losses (E,), best epochs (E,) and the epochs run.
    ``val_fn`` (default ``loss_fn``): the validation loss that stops a member and ranks it."""
    params = [*ens.weights, *ens.biases]
    for p in params:
        p.requires_grad_(True)
    adam = Adam(params, lr=fit.lr, betas=TORCH_BETAS, eps=TORCH_EPS)
    e = ens.members
    n = zx_tr.shape[0]

    def val_loss() -> torch.Tensor:
        with torch.no_grad():
            return (val_fn or loss_fn)(ens.forward(zx_val), zy_val.expand(e, *zy_val.shape))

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
                grads = [p.grad for p in params]
                if fit.weight_decay > 0:  # L2 on the weights (Adam's weight_decay), not biases
                    nw = len(ens.weights)
                    grads = [g + fit.weight_decay * p if k < nw else g
                             for k, (g, p) in enumerate(zip(grads, params, strict=True))]  # fmt: skip
                adam.step(grads)

    stopped = early_stopping(
        params, epoch, val_loss, patience=fit.patience, max_epochs=fit.max_epochs
    )
    nw = len(ens.weights)
    fitted = Ensemble(stopped.best[:nw], stopped.best[nw:], ens.activation, ens.norm, ens.periodic)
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
    p = fit.periodic
    x = torch.cat((angles.features(data.s_t, p), data.a_t.double().unsqueeze(-1)), dim=-1)
    y = _targets(data, fit.reward, p)  # (N, out) float64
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
    out = y.shape[1]
    # gaussian_nll: probabilistic members, a mean and a log-variance per output, fitted by the
    # Gaussian NLL and stopped (and ranked as elites) by the held-out MSE of their means; the
    # rollouts then use the means (the kept ensemble is the mean head: the same shape as MSE's)
    nll = fit.loss == "gaussian_nll"
    sizes = (x.shape[1], *fit.hidden, 2 * out if nll else out)
    weights, biases = Ensemble.init(e, sizes, generator)
    ens = Ensemble(weights, biases, fit.activation, norm, p)
    loss_fn, val_fn = (_gaussian_nll, _mean_mse) if nll else (_mse, None)
    fitted, best_val, best_epoch, epoch = _train(
        ens, zx_tr, zy_tr, zx_val, zy_val, fit, generator, loss_fn, val_fn
    )
    if nll:  # the mean head for rollouts and the kernels
        fitted = Ensemble(
            fitted.weights[:-1] + [fitted.weights[-1][..., :out].contiguous()],
            fitted.biases[:-1] + [fitted.biases[-1][..., :out].contiguous()],
            fitted.activation, fitted.norm, fitted.periodic,
        )  # fmt: skip
    if fit.elites is not None and fit.elites < e:  # the members of lowest held-out error
        keep = sorted(torch.argsort(best_val, stable=True)[: fit.elites].tolist())
        fitted = Ensemble(
            [w[keep] for w in fitted.weights], [b[keep] for b in fitted.biases],
            fitted.activation, fitted.norm, fitted.periodic,
        )  # fmt: skip
        log.info("learned model: elites %s of %d members (held-out MSE)", keep, e)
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
    s = angles.features(data.s_tp1, fit.periodic)
    label = data.terminal_t.to(DTYPE).unsqueeze(-1)  # (N, 1) in {0, 1}
    s_tr = s[train_idx]
    one = torch.ones(1, dtype=torch.float64)
    norm = Normaliser(
        x_mean=s_tr.mean(0), x_std=s_tr.std(0).clamp_min(1e-12), y_mean=one * 0, y_std=one
    )
    z = ((s - norm.x_mean) / norm.x_std).to(DTYPE)
    weights, biases = Ensemble.init(1, (s.shape[1], *fit.hidden, 1), generator)
    net = Ensemble(weights, biases, fit.activation, norm, fit.periodic)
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
    :func:`qmax.data.user_data.digest` of the required arrays, without their names (the cache key's
    bytes since caches were first written: a named digest would invalidate them)."""
    return user_data.digest(data, user_data.REQUIRED, named=False)


LATER_SETTINGS = {"periodic": (), "weight_decay": 0.0, "elites": None, "loss": "mse"}  # defaults


def cache_metadata(data: Transitions, fit: EnsembleSettings) -> dict:
    """What a cached model must have been built from to be used for this request."""
    return {
        "format": CACHE_FORMAT,
        "model": "ensemble of MLPs predicting s_tp1 - s_t (and r_t if reward=learned)",
        "dataset_sha256": dataset_digest(data),
        "dataset_size": len(data),
        # the later settings only where they are not their defaults: the key of a model
        # without them is the one it always had
        "settings": {
            k: list(v) if isinstance(v, tuple) else v
            for k, v in asdict(fit).items()
            if k not in LATER_SETTINGS or v != LATER_SETTINGS[k]
        },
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
    (ens, report, val_idx, classifier), cached = cache.load_or_build(
        pt, meta_path, expected,
        read=lambda path: _read_fitted(path, fit),
        build=lambda: fit_ensemble(data, fit),
        save=_save_fitted, what="learned model", logger=log,
    )  # fmt: skip
    return ens, report, val_idx, classifier, cached


def _read_fitted(pt: Path, fit: EnsembleSettings):
    """A cached fit as ``fit_ensemble`` returns it, refused when it does not match ``fit``."""
    saved = torch.load(pt, weights_only=True)
    ens = Ensemble.from_state(saved["ensemble"])
    term = saved.get("termination")
    classifier = None if term is None else TerminationClassifier.from_state(term)
    if (classifier is not None) != (fit.termination == "learned"):
        raise ValueError("the termination classifier does not match the settings")
    kept = fit.members if fit.elites is None else min(fit.elites, fit.members)
    if ens.members != kept:
        return None, f"cache holds {ens.members} members, not {kept}"
    return (ens, FitReport(**saved["report"]), saved["val_idx"], classifier), None


def _save_fitted(fitted, path: Path) -> None:
    ens, report, val_idx, classifier = fitted
    obj = {"ensemble": ens.state(), "report": asdict(report), "val_idx": val_idx}
    if classifier is not None:
        obj["termination"] = classifier.state()
    torch.save(obj, path)
