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

As a rollout model (``model(s_t, a_t) -> Transition``, the interface of :mod:`qmax.method.rollout`):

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

The package's rooms: ``settings`` (the typed config's values, constants), ``ensemble`` (the
members and the termination classifier), ``fit`` (their fitting and the on-disk cache), ``model``
(the rollout model and its builder), ``quality`` (the error metrics).
"""

from qmax.models.learned.ensemble import Ensemble, Normaliser, TerminationClassifier
from qmax.models.learned.fit import (
    FitReport,
    cache_metadata,
    cache_paths,
    dataset_digest,
    fit_ensemble,
    fit_termination,
    load_or_fit,
)
from qmax.models.learned.model import LearnedModel, StepModel, build
from qmax.models.learned.quality import (
    iteration_metrics,
    one_step_errors,
    open_loop_errors,
    quality_metrics,
    termination_errors,
)
from qmax.models.learned.settings import (
    ACTIVATIONS,
    CACHE_FORMAT,
    DTYPE,
    MEMBERS_USE,
    PESSIMISM,
    REWARDS,
    TERMINATIONS,
    EnsembleSettings,
    UseSettings,
    settings,
)

__all__ = [
    "ACTIVATIONS", "CACHE_FORMAT", "DTYPE", "MEMBERS_USE", "PESSIMISM", "REWARDS", "TERMINATIONS",
    "Ensemble", "EnsembleSettings", "FitReport", "LearnedModel", "Normaliser", "StepModel",
    "TerminationClassifier", "UseSettings", "build", "cache_metadata", "cache_paths",
    "dataset_digest", "fit_ensemble", "fit_termination", "iteration_metrics", "load_or_fit",
    "one_step_errors", "open_loop_errors", "quality_metrics", "settings", "termination_errors",
]  # fmt: skip
