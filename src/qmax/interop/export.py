"""The controller a user takes away: a run's greedy policy as a TorchScript module on Gymnasium
observations.

``Controller(obs) = argmax_a Q(state(obs), a)``: (B, obs_dim) float -> (B,) int64, ties to the
lowest action index, by the function :meth:`qmax.method.networks.QNetwork.q_values` computes with
(:func:`qmax.method.networks.q_values_of`, compiled here by TorchScript: float32, the normalizer's
shift/scale and output scale), so that on the same float32 states it returns the actions of
``QNetwork.greedy``. Its parameters
come from a checkpoint (``checkpoints/q_iter_NNN.pt``, a ``QNetwork.state_dict()``); the layer
sizes are read from the tensors' shapes (``network.average`` makes the hidden layer wider than
``network.hidden`` says), the activation from the run's param ``network.activation``.

``state(obs)`` is the environment's observation -> internal state conversion, named by
:attr:`qmax.envs.Env.observation` (:data:`OBSERVATIONS`):

* ``identity``: the observation is the state (cart-pole, mountain car, ``env=none``);
* ``acrobot``: ``[cos t1, sin t1, cos t2, sin t2, dt1, dt2] ->
  [atan2(sin t1, cos t1), atan2(sin t2, cos t2), dt1, dt2]`` (:func:`acrobot_state`), computed
  in float64 and rounded to float32 once, as the network rounds a float64 state. Gymnasium's
  observation is float32, so the velocities come out exactly ``float32(dtheta)`` and the angles
  within about an ulp of ``float32(theta)``;
* ``pendulum``: ``[cos th, sin th, thdot] -> [atan2(sin th, cos th), thdot]`` (:func:`pendulum_state`,
  the same way): the angle in ``(-pi, pi]``, as the method's pendulum state wraps it.

A continuous action's env is run on a grid of candidate actions (:mod:`qmax.envs.grid`): the
controller emits the box action itself, ``Controller(obs) = action_values[argmax_a Q(state(obs),
a)]``: (B, obs_dim) float -> (B, 1) float32, what Gymnasium's ``step`` takes
(``env.step(controller(obs)[0].numpy())``); :meth:`Controller.action_index` gives the candidate's
index, and the metadata's ``action_values`` list the candidates.

Layers, in order: pure functions on plain dicts (:func:`info_from_run`,
:func:`selected_iteration`, :func:`metadata`), the module (:class:`Controller`), saving
(:func:`save`: ``torch.jit.save`` with the metadata as the extra file ``qmax.json``), and the
MLflow reader (:func:`from_run`) that ``src/export.py`` and :mod:`qmax.interop.registry` use. A saved
controller needs only ``torch`` to run: ``torch.jit.load(path)(obs)``.

(No ``from __future__ import annotations`` here: TorchScript reads the module's class
annotations as types, not strings.)
"""

import json
import math
import re
import tempfile
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch

from qmax import choices
from qmax.method.actor import HALF_KEY, PERIODIC_KEY, SCALE_KEY, SHIFT_KEY
from qmax.method.networks import ACTIVATIONS, DTYPE, Normalizer, q_values_of, state_layers

OBSERVATIONS = ("identity", "acrobot", "pendulum")  # the observation -> state conversions
ACROBOT_OBS_DIM = 6  # [cos t1, sin t1, cos t2, sin t2, dt1, dt2]
PENDULUM_OBS_DIM = 3  # [cos th, sin th, thdot]
NO_ENV = choices.NO_ENV  # env.name of a user's own dataset: observation = state, sizes from tags
SELECT_BY = choices.SELECT_BY  # the offline metrics a selection may maximise
METADATA_FILE = "qmax.json"  # the extra file of a saved controller
CHECKPOINT = choices.CHECKPOINT  # Q_i's state_dict
CHECKPOINT_RE = re.compile(r"^checkpoints/q_iter_(\d+)\.pt$")


class ControllerError(RuntimeError):
    """A controller cannot be built: the message names the run, what is missing and what to do."""


# -- observations ------------------------------------------------------------------------------
def observation_dim(observation: str, state_dim: int) -> int:
    """The length of one observation for a conversion and the internal state's length ``d``."""
    if observation == "identity":
        return state_dim
    if observation == "acrobot":
        return ACROBOT_OBS_DIM
    if observation == "pendulum":
        return PENDULUM_OBS_DIM
    raise ControllerError(f"unknown observation conversion {observation!r}: known {OBSERVATIONS}")


def acrobot_state(obs: torch.Tensor) -> torch.Tensor:
    """Acrobot-v1's observation (B, 6) -> internal state (B, 4) float64:
    ``theta_k = atan2(sin theta_k, cos theta_k)`` in ``(-pi, pi]``, velocities as they are."""
    o = obs.to(torch.float64)
    theta1 = torch.atan2(o[:, 1], o[:, 0])
    theta2 = torch.atan2(o[:, 3], o[:, 2])
    return torch.stack([theta1, theta2, o[:, 4], o[:, 5]], dim=1)


def pendulum_state(obs: torch.Tensor) -> torch.Tensor:
    """Pendulum-v1's observation (B, 3) -> internal state (B, 2) float64:
    ``th = atan2(sin th, cos th)`` in ``(-pi, pi]``, the velocity as it is."""
    o = obs.to(torch.float64)
    return torch.stack([torch.atan2(o[:, 1], o[:, 0]), o[:, 2]], dim=1)


# -- what a run says about its controller ---------------------------------------------------------
@dataclass(frozen=True)
class ControllerInfo:
    """What a controller needs besides its tensors, and the metadata it carries."""

    env: str  # env.name of the run (NO_ENV: a user's own dataset)
    observation: str  # one of OBSERVATIONS
    state_dim: int  # d, the network's state inputs
    n_actions: int  # A; actions 0 .. A-1
    action_names: tuple[str, ...]
    activation: str  # network.activation
    run_id: str = ""
    experiment: str = ""
    iteration: int = -1  # the checkpoint's iteration
    selection: str = ""  # how the iteration was chosen, in words
    run_key: str = ""  # tag run_key: the config (+ code version) hash
    code_version: str = ""  # tag code_version
    action_values: tuple[float, ...] = ()  # a grid view's box action of each index (else empty)
    extra: dict[str, str] = field(default_factory=dict)  # e.g. mode, seed

    @property
    def obs_dim(self) -> int:
        return observation_dim(self.observation, self.state_dim)


def _int_tag(tags: Mapping[str, str], key: str, run_id: str) -> int | None:
    if key not in tags:
        return None
    try:
        return int(tags[key])
    except ValueError:
        raise ControllerError(f"run {run_id}: tag {key}={tags[key]!r} is not an integer") from None


def info_from_run(
    params: Mapping[str, str], tags: Mapping[str, str], run_id: str = "", experiment: str = ""
) -> ControllerInfo:
    """The controller's environment and network facts from a run's params and tags.

    Environment: param ``env.name``, else tag ``env``. ``state_dim`` and ``n_actions``: the tags
    of those names (every newer run logs them), else the environment registry's (older runs);
    env ``none`` has no registry entry, so it needs the tags. Observation conversion and action
    names: the registry's ``Env`` (env ``none``: identity, actions ``a0 .. a{A-1}`` as
    :func:`qmax.envs.from_data` names them).
    """
    from qmax import envs

    name = params.get("env.name") or tags.get("env")
    if not name:
        raise ControllerError(f"run {run_id}: neither a param env.name nor a tag env")
    state_dim = _int_tag(tags, "state_dim", run_id)
    n_actions = _int_tag(tags, "n_actions", run_id)
    if name == NO_ENV:
        if state_dim is None or n_actions is None:
            raise ControllerError(
                f"run {run_id}: env {NO_ENV!r} (a dataset without an environment) needs the tags "
                f"state_dim and n_actions; the run has {sorted(tags)}"
            )
        observation, action_names = "identity", tuple(f"a{j}" for j in range(n_actions))
        action_values = ()
    else:
        try:
            env = envs.get(name)
        except ValueError as err:
            raise ControllerError(f"run {run_id}: {err}") from None
        state_dim = env.state_dim if state_dim is None else state_dim
        n_actions = env.n_actions if n_actions is None else n_actions
        observation = env.observation
        action_names = tuple(env.action_names)
        action_values = tuple(env.action_values or ())
        if len(action_names) != n_actions:
            action_names = tuple(f"a{j}" for j in range(n_actions))
    activation = params.get("network.activation")
    if activation not in ACTIVATIONS:
        raise ControllerError(
            f"run {run_id}: param network.activation is {activation!r}; a controller needs one "
            f"of {sorted(ACTIVATIONS)}"
        )
    if observation not in OBSERVATIONS:
        raise ControllerError(
            f"env {name!r}: observation conversion {observation!r} is not one of {OBSERVATIONS}"
        )
    return ControllerInfo(
        env=name, observation=observation, state_dim=state_dim, n_actions=n_actions,
        action_names=action_names, activation=activation, run_id=run_id, experiment=experiment,
        run_key=tags.get("run_key", ""), code_version=tags.get("code_version", ""),
        action_values=action_values if len(action_values) == n_actions else (),
    )  # fmt: skip


def selected_iteration(values: Mapping[int, float]) -> int:
    """The iteration with the highest value (``policy_value`` or ``model_survival``), ties to the
    earliest, NaN skipped: the rule of :func:`qmax.analysis.select_policies`."""
    finite = sorted((i, v) for i, v in values.items() if not math.isnan(v))
    if not finite:
        raise ControllerError("no finite value to select an iteration by")
    best = max(v for _, v in finite)
    return next(i for i, v in finite if v == best)


def metadata(info: ControllerInfo) -> dict:
    """The JSON-able metadata of a controller (``qmax.json`` in the saved file)."""
    d = asdict(info)
    d["action_names"] = list(info.action_names)
    d["obs_dim"] = info.obs_dim
    d["action_values"] = list(info.action_values)
    if info.action_values:
        d["output"] = (
            "the box action action_values[argmax_a Q(s, a)] (ties to the lowest index): (B, 1) "
            "float32, what Gymnasium's step takes; action_index(obs): the index a, (B,) int64"
        )
    else:
        d["output"] = "greedy action argmax_a Q(s, a), ties to the lowest index: (B,) int64"
    d["input"] = f"Gymnasium observations: (B, {info.obs_dim}) float32"
    return d


# -- the module ----------------------------------------------------------------------------------
class _Dense(torch.nn.Module):
    """A layer after the first: ``weight`` (in, out) as ``QNetwork`` stores it, ``bias`` (out,)."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor):
        super().__init__()
        self.register_buffer("weight", weight)
        self.register_buffer("bias", bias)


def layer_tensors(state: Mapping[str, torch.Tensor]) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """``[(W_l (in, out), b_l (out,))]`` from a checkpoint: :func:`qmax.method.networks.state_layers`
    (the layout ``QNetwork`` computes with), its complaints as :class:`ControllerError`."""
    try:
        return state_layers(state)
    except ValueError as err:
        raise ControllerError(str(err)) from None


# the ControllerInfo fields a Controller carries as attributes (besides action_names, a list)
_INFO_ATTRIBUTES = ("observation", "activation", "state_dim", "obs_dim", "n_actions", "env",
                    "run_id", "experiment", "iteration", "selection", "run_key", "code_version")  # fmt: skip


class Controller(torch.nn.Module):
    """``forward(obs) = argmax_a Q(states(obs), a)``: (B, obs_dim) -> (B,) int64 (ties: lowest);
    a continuous action's env: ``action_values[argmax_a Q(states(obs), a)]``, (B, 1) float32.

    ``q_values(s)`` is ``QNetwork.q_values``: the same function,
    :func:`qmax.method.networks.q_values_of`, on the checkpoint's layers (:func:`layer_tensors`) and
    normalizer, compiled by TorchScript (the first layer shared by the actions, then
    ``h <- b_l + act(h) W_l`` batched over them; ``* out_scale`` when normalised). A per-action
    head (``network.head=per_action``: ``W_0`` (d, H), the last layer A outputs) is an MLP on the
    (normalised) state whose outputs are the actions' values. Scripted by :func:`script`; the
    metadata are attributes too (``env``, ``run_id``, ``iteration``, ``action_names``, ...).

    An actor's checkpoint (``policy.actor``: :mod:`qmax.method.actor`, its
    :data:`~qmax.method.actor.HALF_KEY`) is the MLP ``f`` with one output on the state's
    features (:func:`qmax.method.actor.features`: an angle's cosine and sine, the other variables
    standardised), computed by the same function as a per-action head's; ``forward`` emits the box
    action at its real candidate index ``u = half (1 + tanh f)``, interpolated between the
    neighbouring candidates (:func:`qmax.envs.grid.at_index`, in float32), and
    ``action_index`` the nearest candidate (halves to even).
    """

    observation: str
    activation: str
    obs_dim: int
    state_dim: int
    n_actions: int
    normalized: bool
    per_action: bool
    out_scale: float
    env: str
    run_id: str
    experiment: str
    iteration: int
    selection: str
    run_key: str
    code_version: str
    action_names: list[str]
    continuous: bool  # the env's actions are boxes: forward emits action_values[a]
    actor: bool  # an actor's checkpoint: forward emits the box action at u(s)
    half: float  # an actor's (G - 1) / 2 (0 otherwise)
    actor_periodic: list[int]  # an actor's periodic state variables (their cosine and sine)
    qmax_json: str
    one: float  # 1.0, an attribute (not a constant): see qmax.method.networks.q_values_of

    def __init__(self, state: Mapping[str, torch.Tensor], info: ControllerInfo):
        super().__init__()
        self.one = 1.0
        layers = layer_tensors(state)
        w0, b0 = layers[0]
        # the head, from the shapes: [s, a] -> 1 (action_input) or s -> A (per_action)
        n_out = layers[-1][0].shape[1]
        self.actor = HALF_KEY in state
        self.half = float(state[HALF_KEY]) if self.actor else 0.0
        self.per_action = (w0.shape[0] == info.state_dim and n_out > 1) or self.actor
        d = info.state_dim
        periodic = state[PERIODIC_KEY] if self.actor else torch.zeros(d)
        self.actor_periodic = [int(j) for j in torch.nonzero(periodic).flatten()]
        actor_shift = state[SHIFT_KEY].to(DTYPE) if self.actor else torch.zeros(d, dtype=DTYPE)
        actor_scale = state[SCALE_KEY].to(DTYPE) if self.actor else torch.ones(d, dtype=DTYPE)
        n_in = d + len(self.actor_periodic)
        if self.actor and (w0.shape[0] != n_in or n_out != 1 or periodic.shape != (d,)):
            raise ControllerError(
                f"run {info.run_id}: an actor's checkpoint needs {n_in} inputs (the features of "
                f"{d} state variables) and 1 output, it has {w0.shape[0]} and {n_out}"
            )
        if self.actor and not info.action_values:
            raise ControllerError(
                f"run {info.run_id}: an actor's checkpoint, but env {info.env!r} has no "
                "continuous action"
            )
        if not self.per_action and n_out != 1:
            raise ControllerError(
                f"run {info.run_id}: the checkpoint's last layer has {n_out} outputs and its "
                f"first {w0.shape[0]} inputs: neither [s, a] -> 1 nor s -> {info.n_actions}"
            )
        if not self.per_action and w0.shape[0] != info.state_dim + 1:
            raise ControllerError(
                f"run {info.run_id}: the checkpoint's first layer has {w0.shape[0]} inputs, but "
                f"env {info.env!r} has state_dim {info.state_dim} (+1 for the action with "
                f"network.head=action_input)"
            )
        if self.per_action and not self.actor and layers[-1][0].shape[1] != info.n_actions:
            raise ControllerError(
                f"run {info.run_id}: the checkpoint's last layer has {layers[-1][0].shape[1]} "
                f"outputs, but env {info.env!r} has {info.n_actions} actions"
            )
        self.register_buffer("w0", w0)
        self.register_buffer("b0", b0)
        self.register_buffer("actor_shift", actor_shift)
        self.register_buffer("actor_scale", actor_scale)
        self.layers = torch.nn.ModuleList(_Dense(w, b) for w, b in layers[1:])
        norm = Normalizer.from_state(state)
        self.normalized = norm is not None
        d1 = (info.state_dim + 1,)
        if norm is not None:
            shift, scale = norm.shift, norm.scale
            if shift.shape != d1 or scale.shape != d1:
                raise ControllerError(
                    f"checkpoint normalizer: shift {tuple(shift.shape)}, scale "
                    f"{tuple(scale.shape)}, expected {d1}"
                )
            self.out_scale = norm.out_scale
        else:
            shift, scale = torch.zeros(d1, dtype=DTYPE), torch.ones(d1, dtype=DTYPE)
            self.out_scale = 1.0
        self.register_buffer("shift", shift)
        self.register_buffer("scale", scale)
        for name in _INFO_ATTRIBUTES:  # observation, activation, ... env, run_id, ...
            setattr(self, name, getattr(info, name))
        self.action_names = list(info.action_names)
        self.continuous = bool(info.action_values)
        self.register_buffer("action_values", torch.tensor(info.action_values, dtype=DTYPE))
        self.qmax_json = json.dumps(metadata(info), sort_keys=True)

    @torch.jit.export
    def states(self, obs: torch.Tensor) -> torch.Tensor:
        """Observations (B, obs_dim) -> internal states (B, d) float32."""
        if obs.dim() != 2 or obs.size(1) != self.obs_dim:
            raise ValueError(
                "expected a batch of observations of shape (B, "
                + str(self.obs_dim)
                + "), got "
                + str(obs.shape)
            )
        if self.observation == "acrobot":
            return acrobot_state(obs).to(torch.float32)
        if self.observation == "pendulum":
            return pendulum_state(obs).to(torch.float32)
        return obs.to(torch.float32)

    @torch.jit.export
    def q_values(self, s: torch.Tensor) -> torch.Tensor:
        """``Q(s, a)`` for every action: internal states (B, d) -> (B, A) float32."""
        weights, biases = [self.w0], [self.b0]
        for layer in self.layers:
            weights.append(layer.weight)
            biases.append(layer.bias)
        shift: torch.Tensor | None = None
        scale: torch.Tensor | None = None
        if self.normalized:
            shift, scale = self.shift, self.scale
        return q_values_of(
            s.to(torch.float32), weights, biases, self.activation, self.per_action,
            self.n_actions, shift, scale, self.out_scale, self.one,
        )  # fmt: skip

    @torch.jit.export
    def actor_features(self, s: torch.Tensor) -> torch.Tensor:
        """An actor's features of internal states (B, d) -> (B, d + p) float32
        (:func:`qmax.method.actor.features`)."""
        s32 = s.to(torch.float32)
        cols: list[torch.Tensor] = []
        for j in range(self.state_dim):
            if j in self.actor_periodic:
                cols.append(torch.cos(s32[:, j]))
                cols.append(torch.sin(s32[:, j]))
            else:
                cols.append((s32[:, j] - self.actor_shift[j]) * self.actor_scale[j])
        return torch.stack(cols, 1)

    @torch.jit.export
    def actor_index(self, s: torch.Tensor) -> torch.Tensor:
        """An actor's real candidate index ``u = half (1 + tanh f(x(s)))``: internal states
        (B, d) -> (B,) float32."""
        return self.half * (1.0 + torch.tanh(self.q_values(self.actor_features(s))[:, 0]))

    @torch.jit.export
    def box_at(self, u: torch.Tensor) -> torch.Tensor:
        """The box action at real candidate indices ``u`` (B,): the neighbouring candidates
        interpolated (:func:`qmax.envs.grid.at_index`), (B, 1) float32."""
        top = self.action_values.size(0) - 1
        a = torch.clamp(u, 0.0, float(top))
        k = torch.clamp(torch.floor(a), max=float(top - 1)).to(torch.int64)
        low, high = self.action_values[k], self.action_values[k + 1]
        return (low + (a - k.to(torch.float32)) * (high - low)).unsqueeze(1)

    @torch.jit.export
    def action_index(self, obs: torch.Tensor) -> torch.Tensor:
        """The greedy action's index on observations: (B, obs_dim) -> (B,) int64 (an actor's:
        the candidate nearest to its real index)."""
        s = self.states(obs)
        if self.actor:
            return torch.round(self.actor_index(s)).to(torch.int64)
        return torch.argmax(self.q_values(s), dim=1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Greedy actions on observations: (B, obs_dim) -> (B,) int64 (the index); a continuous
        action's env: the box action ``action_values[index]``, (B, 1) float32; an actor's: the
        box action at its real index."""
        if self.actor:
            return self.box_at(self.actor_index(self.states(obs)))
        a = self.action_index(obs)
        if self.continuous:
            return self.action_values[a].unsqueeze(1)
        return a


class OnnxGraph(torch.nn.Module):
    """What an ONNX controller computes: observations (B, obs_dim) float32 -> the greedy actions
    (B,) int64 (a continuous action's env: the box actions (B, 1) float32) and the Q-values (B, A)
    float32 of :class:`Controller`, by its own
    :meth:`Controller.q_values`. One difference: acrobot's angles ``atan2(sin, cos)`` are taken in
    float32 (ONNX Runtime has no float64 ``Atan``), so they may differ from the TorchScript
    controller's by an ulp of float32."""

    def __init__(self, controller: Controller):
        super().__init__()
        self.controller = controller

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c = self.controller
        o = obs.to(torch.float32)
        if c.observation == "acrobot":
            theta1 = torch.atan2(o[:, 1], o[:, 0])
            theta2 = torch.atan2(o[:, 3], o[:, 2])
            o = torch.stack([theta1, theta2, o[:, 4], o[:, 5]], dim=1)
        elif c.observation == "pendulum":
            o = torch.stack([torch.atan2(o[:, 1], o[:, 0]), o[:, 2]], dim=1)
        if c.actor:  # the box action, and the real candidate index (B, 1) as its second output
            u = c.actor_index(o)
            return c.box_at(u), u.unsqueeze(1)
        q = c.q_values(o)
        a = torch.argmax(q, dim=1)
        if c.continuous:
            return c.action_values[a].unsqueeze(1), q
        return a, q


ONNX_INPUT, ONNX_OUTPUTS = "observation", ("action", "q_values")  # the ONNX graph's names


def onnx_model(controller: Controller, meta: Mapping):
    """The ONNX model (an ``onnx.ModelProto``) of ``controller``: input ``observation`` (B,
    obs_dim) float32, outputs ``action`` (B,) int64 (a continuous action's env: (B, 1) float32,
    the box action) and ``q_values`` (B, A) float32 (a dynamic
    batch), exported by PyTorch's ONNX exporter (``torch.onnx.export(dynamo=True)``; needs the
    ``onnx`` extra), with ``meta`` as the model's metadata ``qmax.json``."""
    import io

    import onnx

    graph = OnnxGraph(controller.eval()).eval()
    example = torch.zeros(2, controller.obs_dim, dtype=torch.float32)
    buf = io.BytesIO()
    program = torch.onnx.export(
        graph, (example,), input_names=[ONNX_INPUT], output_names=list(ONNX_OUTPUTS),
        dynamic_shapes=({0: torch.export.Dim("batch")},), dynamo=True, verbose=False,
    )  # fmt: skip
    program.save(buf)
    model = onnx.load_from_string(buf.getvalue())
    entry = model.metadata_props.add()
    entry.key, entry.value = METADATA_FILE, json.dumps(dict(meta), indent=2, sort_keys=True)
    return model


def save_onnx(controller: Controller, path: Path | str, meta: Mapping) -> Path:
    """:func:`onnx_model` written to ``path`` (a temporary file beside it first, then renamed, so
    that an interrupted save leaves no half file); returns the path."""
    import onnx

    model = onnx_model(controller, meta)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".tmp", delete=False) as fh:
        tmp = Path(fh.name)
    try:
        onnx.save(model, str(tmp))
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def onnx_metadata(path: Path | str) -> dict:
    """The ``qmax.json`` of a saved ONNX controller (its metadata property)."""
    import onnx

    props = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    return json.loads(props[METADATA_FILE])


def metadata_of(module: Controller) -> dict:
    """The metadata a controller was built with (:func:`metadata` of its info)."""
    return json.loads(module.qmax_json)


def script(controller: Controller) -> torch.jit.ScriptModule:
    return torch.jit.script(controller.eval())


def save(module: torch.jit.ScriptModule, path: Path | str, meta: Mapping) -> Path:
    """``torch.jit.save`` with ``meta`` as the extra file ``qmax.json``; returns the path.

    Written to a temporary file beside ``path`` first, then renamed, so that an interrupted save
    leaves no half file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".tmp", delete=False) as fh:
        tmp = Path(fh.name)
    try:
        extra = {METADATA_FILE: json.dumps(dict(meta), indent=2, sort_keys=True)}
        torch.jit.save(module, str(tmp), _extra_files=extra)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def load_metadata(path: Path | str) -> dict:
    """The ``qmax.json`` of a saved controller."""
    extra = {METADATA_FILE: ""}
    torch.jit.load(str(path), _extra_files=extra)
    return json.loads(extra[METADATA_FILE])


# -- from an MLflow run ---------------------------------------------------------------------------
def get_run(client, run_id: str):
    """The run ``run_id`` and its experiment's name, or :class:`ControllerError`."""
    from mlflow.exceptions import MlflowException

    try:
        run = client.get_run(run_id)
    except MlflowException as err:
        raise ControllerError(
            f"no run {run_id!r} in tracking store {client.tracking_uri}: {err.message}"
        ) from None
    if run.data.tags.get("qmax.analysis", "").lower() == "true":
        raise ControllerError(f"run {run_id} is an analysis run, not a training run")
    exp = client.get_experiment(run.info.experiment_id)
    return run, exp.name


def checkpoint_iterations(client, run_id: str) -> list[int]:
    """The iterations whose checkpoint ``checkpoints/q_iter_NNN.pt`` the run logged."""
    found = []
    for f in client.list_artifacts(run_id, "checkpoints"):
        m = CHECKPOINT_RE.match(f.path)
        if m:
            found.append(int(m.group(1)))
    return sorted(found)


def metric_values(client, run_id: str, name: str) -> dict[int, float]:
    """``{step: value}`` of a metric's history (a repeated step keeps the latest value, as the
    analysis's iteration table does)."""
    history = sorted(client.get_metric_history(run_id, name), key=lambda m: (m.step, m.timestamp))
    return {int(m.step): float(m.value) for m in history}


def resolve_iteration(
    client, run, iteration: int | None, select_by: str = "policy_value"
) -> tuple[int, str]:
    """``(iteration, selection rule in words)``: ``iteration`` if given, else the run's iteration
    with the highest ``select_by`` (ties to the earliest); checked against the checkpoints."""
    run_id = run.info.run_id
    have = checkpoint_iterations(client, run_id)
    if not have:
        raise ControllerError(f"run {run_id} has no checkpoints (checkpoints/q_iter_NNN.pt)")
    if iteration is None:
        if select_by not in SELECT_BY:
            raise ControllerError(f"select by one of {SELECT_BY}, got {select_by!r}")
        values = metric_values(client, run_id, select_by)
        if not values:
            raise ControllerError(
                f"run {run_id} has no metric {select_by!r} to select an iteration by "
                f"(it has: {sorted(run.data.metrics) or 'none'}); pass --iteration"
            )
        iteration = selected_iteration(values)
        rule = f"selected: highest {select_by} ({values[iteration]!r}), ties to the earliest"
    else:
        rule = "explicit iteration"
    if iteration not in have:
        raise ControllerError(
            f"run {run_id} has no checkpoint for iteration {iteration} "
            f"({CHECKPOINT.format(iteration)}); it has iterations "
            f"{have[0]}..{have[-1]} ({len(have)} checkpoints)"
        )
    return iteration, rule


def load_checkpoint(client, run_id: str, iteration: int) -> dict[str, torch.Tensor]:
    from mlflow.exceptions import MlflowException

    path = CHECKPOINT.format(iteration)
    with tempfile.TemporaryDirectory() as tmp:
        try:
            local = client.download_artifacts(run_id, path, tmp)
        except (MlflowException, OSError) as err:
            raise ControllerError(f"run {run_id}: cannot download {path}: {err}") from None
        return torch.load(local, weights_only=True)


def from_run(
    client,
    run_id: str,
    iteration: int | None = None,
    select_by: str = "policy_value",
    selection: str | None = None,
) -> Controller:
    """The controller of a run's checkpoint: ``iteration``, or the selected one (see
    :func:`resolve_iteration`); ``selection`` replaces the selection rule's words in the
    metadata (e.g. a selection made by the analysis). Raises :class:`ControllerError` before
    anything is written."""
    run, experiment = get_run(client, run_id)
    info = info_from_run(run.data.params, run.data.tags, run_id, experiment)
    iteration, rule = resolve_iteration(client, run, iteration, select_by)
    tags = run.data.tags
    extra = {k: tags[k] for k in ("mode", "seed", "sweep", "variant") if k in tags}
    info = replace(info, iteration=iteration, selection=selection or rule, extra=extra)
    return Controller(load_checkpoint(client, run_id, iteration), info)
