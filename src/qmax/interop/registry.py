"""The MLflow Model Registry: every analysed run's selected policy as a model version.

One registered model per MLflow experiment, named :func:`model_name` (``<experiment>-controller``,
e.g. ``qmax-cartpole-controller``); one model version per run and selected iteration. A version's
source is an MLflow model logged into that training run's artifacts at
``controller/iter_NNN`` (:data:`ARTIFACT`): the :class:`qmax.interop.export.Controller` scripted with
TorchScript and saved by ``mlflow.pytorch`` with the input signature float32 ``(-1, obs_dim)`` and
the output int64 ``(-1,)``, so that

    mlflow.pytorch.load_model("models:/qmax-cartpole-controller@selected")(obs)   # (B,) actions
    mlflow.pyfunc.load_model("models:/qmax-cartpole-controller@selected").predict(obs_np)

act on a batch of Gymnasium observations. Where the ``onnx`` extra is installed, the same
controller is logged beside it as an MLflow ONNX model at ``controller_onnx/iter_NNN``
(:data:`ONNX_ARTIFACT`, ``mlflow.onnx``: input ``observation``, outputs ``action`` and
``q_values``; :func:`qmax.interop.export.onnx_model`) and the version's tag ``onnx_model`` is
its ``runs:/`` URI. Version tags: ``mode``, ``seed``, ``iteration``,
``selected_by`` and that metric's value (e.g. ``policy_value``), ``selected_success`` (only when
the run logged success rates), ``env``, ``run_key``, ``sweep``.

The alias ``selected`` (:data:`ALIAS`) points at the version of the analysed sweep's best run by
the selection metric (its value at the run's selected iteration; ties to the first run in the
analysis's order). Each analysis moves it to the best of the runs *it* analysed.

Idempotent: a run and iteration that already have a version get no second one (their tags are
refreshed). Two analyses registering the same run at the same moment could both add a version;
the registry has no lock.
"""

from __future__ import annotations

import contextlib
import logging
import math
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from qmax.interop import export

log = logging.getLogger(__name__)

ALIAS = "selected"
ARTIFACT = "controller/iter_{:03d}"  # the MLflow model of a run's iteration, in its artifacts
ONNX_ARTIFACT = "controller_onnx/iter_{:03d}"  # its ONNX flavour beside it (the onnx extra)


def model_name(experiment: str) -> str:
    """The registered model of an experiment's controllers: ``<experiment>-controller``."""
    return f"{experiment}-controller"


@dataclass(frozen=True)
class Pick:
    """One run's selected policy, as the analysis chose it."""

    run_id: str
    mode: str
    seed: str
    iteration: int
    value: float  # the selection metric at `iteration`
    success: float  # selected_success; NaN when the run logged no success rate


def picks(selection: pd.DataFrame, table: pd.DataFrame, select_by: str) -> list[Pick]:
    """The picks of :func:`qmax.analysis.select_policies`' table (``run_id``, ``mode``, ``seed``,
    ``selected_iteration``, ``selected_success`` if present), with ``select_by``'s value read from
    the iteration table at the selected iteration. Runs without a selection (iteration -1)
    are left out."""
    out = []
    for row in selection.to_dict("records"):
        i = int(row["selected_iteration"])
        if i < 0:
            continue
        at = table[(table["run_id"] == row["run_id"]) & (table["iteration"] == i)]
        value = float(at[select_by].iloc[0]) if len(at) and select_by in at else math.nan
        success = row.get("selected_success", math.nan)
        success = math.nan if success is None or pd.isna(success) else float(success)
        out.append(Pick(row["run_id"], str(row["mode"]), str(row["seed"]), i, value, success))
    return out


def best(choices: Sequence[Pick]) -> Pick | None:
    """The pick with the highest value (NaN never wins), ties to the first."""
    finite = [p for p in choices if not math.isnan(p.value)]
    if not finite:
        return None
    top = max(p.value for p in finite)
    return next(p for p in finite if p.value == top)


def version_tags(pick: Pick, select_by: str, sweep: str) -> dict[str, str]:
    """The tags that describe a pick: ``mode``, ``seed``, ``iteration``, ``selected_by``, the
    metric's value under its own name, ``selected_success`` (only when finite), ``sweep``."""
    tags = {
        "mode": pick.mode,
        "seed": pick.seed,
        "iteration": str(pick.iteration),
        "selected_by": select_by,
        select_by: repr(pick.value),
        "sweep": sweep,
    }
    if not math.isnan(pick.success):
        tags["selected_success"] = repr(pick.success)
    return tags


def signature(obs_dim: int):
    """Input float32 ``(-1, obs_dim)`` observations, output int64 ``(-1,)`` actions."""
    import numpy as np
    from mlflow.models import ModelSignature
    from mlflow.types import Schema, TensorSpec

    return ModelSignature(
        inputs=Schema([TensorSpec(np.dtype(np.float32), (-1, obs_dim))]),
        outputs=Schema([TensorSpec(np.dtype(np.int64), (-1,))]),
    )


class _DropMessage(logging.Filter):
    def __init__(self, text: str):
        super().__init__()
        self.text = text

    def filter(self, record: logging.LogRecord) -> bool:
        return self.text not in record.getMessage()


@contextlib.contextmanager
def _quiet_pickle_warning() -> Iterator[None]:
    """``mlflow.pytorch`` warns that a non-pt2 save is a pickle; a ScriptModule is saved by
    ``torch.jit.save`` (a TorchScript archive), so the warning does not apply here."""
    logger = logging.getLogger("mlflow.pytorch")
    drop = _DropMessage("Pickle or CloudPickle")
    logger.addFilter(drop)
    try:
        yield
    finally:
        logger.removeFilter(drop)


def log_controller(client, module: export.Controller, meta: Mapping) -> str:
    """Save ``module`` scripted as an MLflow pytorch model and log it into its run's artifacts at
    ``controller/iter_NNN``; returns the ``runs:/`` URI."""
    import mlflow.pytorch
    import torch

    path = ARTIFACT.format(module.iteration)
    scripted = export.script(module)
    with tempfile.TemporaryDirectory() as tmp, _quiet_pickle_warning():
        local = Path(tmp) / "model"
        mlflow.pytorch.save_model(
            scripted,
            str(local),
            signature=signature(module.obs_dim),
            metadata={"qmax": dict(meta)},
            pip_requirements=[f"torch=={torch.__version__.split('+')[0]}"],
            serialization_format="pickle",  # the only format mlflow takes for a ScriptModule
        )
        client.log_artifacts(module.run_id, str(local), path)
    return f"runs:/{module.run_id}/{path}"


def onnx_available() -> bool:
    """Whether the ``onnx`` extra (onnx and onnxscript, for PyTorch's exporter) is installed."""
    import importlib.util

    return all(importlib.util.find_spec(m) is not None for m in ("onnx", "onnxscript"))


def log_onnx_controller(client, module: export.Controller, meta: Mapping) -> str:
    """``module`` as an MLflow ONNX model (:func:`qmax.interop.export.onnx_model`) in its run's
    artifacts at ``controller_onnx/iter_NNN``; returns the ``runs:/`` URI."""
    import mlflow.onnx

    path = ONNX_ARTIFACT.format(module.iteration)
    with tempfile.TemporaryDirectory() as tmp:
        local = Path(tmp) / "model"
        mlflow.onnx.save_model(
            export.onnx_model(module, meta), str(local), metadata={"qmax": dict(meta)},
            pip_requirements=["onnxruntime"],
        )  # fmt: skip
        client.log_artifacts(module.run_id, str(local), path)
    return f"runs:/{module.run_id}/{path}"


def ensure_registered_model(client, name: str, experiment: str) -> None:
    from mlflow.exceptions import MlflowException

    description = (
        f"Greedy controllers of MLflow experiment {experiment!r} (qmax): one version per analysed "
        "run, at its selected iteration. Input: (B, obs_dim) float32 Gymnasium observations; "
        f"output: (B,) int64 actions. Alias {ALIAS!r}: the best run of the latest analysed "
        "sweep by the analysis's selection metric."
    )
    try:
        client.create_registered_model(name, description=description)
    except MlflowException as err:
        if err.error_code != "RESOURCE_ALREADY_EXISTS":
            raise


def find_version(client, name: str, run_id: str, iteration: int):
    """The existing version of ``run_id`` at ``iteration`` (the lowest), or None."""
    found = client.search_model_versions(f"name = '{name}' and run_id = '{run_id}'")
    same = [v for v in found if v.tags.get("iteration") == str(iteration)]
    return min(same, key=lambda v: int(v.version)) if same else None


@dataclass(frozen=True)
class Registration:
    """What :func:`register` did: the model, each run's version, the new ones, the alias."""

    name: str
    versions: dict[str, str] = field(default_factory=dict)  # run_id -> version
    created: tuple[str, ...] = ()  # versions added by this call
    selected: str | None = None  # the version the alias points at (None: no finite value)

    def describe(self) -> str:
        alias = f"alias {ALIAS!r} -> version {self.selected}" if self.selected else "no alias"
        return (
            f"registered model {self.name!r}: {len(self.versions)} run(s), "
            f"{len(self.created)} new version(s), {alias}"
        )


def register(
    client, experiment: str, choices: Sequence[Pick], *, select_by: str, sweep: str = ""
) -> Registration:
    """Register each pick's controller (see the module docstring) and point the alias at the
    best. Raises :class:`qmax.interop.export.ControllerError` when a run cannot give a controller."""
    name = model_name(experiment)
    ensure_registered_model(client, name, experiment)
    rule = f"analysis: highest {select_by}, ties to the earliest iteration"
    versions, created = {}, []
    for pick in choices:
        tags = version_tags(pick, select_by, sweep)
        existing = find_version(client, name, pick.run_id, pick.iteration)
        if existing is None:
            module = export.from_run(client, pick.run_id, pick.iteration, selection=rule)
            meta = export.metadata_of(module)
            source = log_controller(client, module, meta)
            tags.update(env=module.env, run_key=module.run_key)
            if onnx_available():  # an optional flavour: its failure never fails the analysis
                try:
                    tags["onnx_model"] = log_onnx_controller(client, module, meta)
                except Exception as err:  # noqa: BLE001 (the exporter raises many kinds)
                    log.warning(
                        "registry: no ONNX flavour for run %s iteration %d: %s: %s",
                        pick.run_id, pick.iteration, type(err).__name__, err,
                    )  # fmt: skip
            mv = client.create_model_version(name, source, run_id=pick.run_id, tags=tags)
            version = str(mv.version)
            created.append(version)
        else:  # the run and iteration are registered: refresh what the pick says about them
            version = str(existing.version)
            for k, v in tags.items():
                if existing.tags.get(k) != v:
                    client.set_model_version_tag(name, version, k, v)
        versions[pick.run_id] = version
    top = best(choices)
    selected = versions[top.run_id] if top is not None else None
    if selected is not None:
        client.set_registered_model_alias(name, ALIAS, selected)
    return Registration(name, versions, tuple(created), selected)
