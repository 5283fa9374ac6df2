"""The Q-network: an MLP on ``(state, action)`` with one output (``network.head=action_input``,
the paper's) or on the state with one output per action (``per_action``), on one flat parameter
vector.

The parameters live in one flat float32 tensor with per-layer views, so that the fit can run
Adam on a single tensor and copy the best parameters with one ``clone``; forward and backward
are written out by hand (the network is tiny: per-op overhead, not arithmetic, is the cost).
``state_dict()`` is that of the equivalent ``nn.Sequential(Linear, act, ..., Linear)``, so a
checkpoint loads into plain PyTorch with ``torch.load(path, weights_only=True)``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch

from qmax.choices import ACTION_INPUT, HEADS, PER_ACTION
from qmax.method import activations

DTYPE = torch.float32  # network arithmetic; dynamics and rollout sums stay float64

ACTIVATIONS = activations.Q_NETWORK  # network.activation: name -> activations.Activation
# network.head: ACTION_INPUT, PER_ACTION (qmax.choices, imported above; HEADS lists them)


def layer_sizes(
    state_dim: int, n_actions: int, hidden: Sequence[int], head: str
) -> tuple[int, ...]:
    """The MLP's widths, input to output: ``(d + 1, *hidden, 1)`` for the action-input head,
    ``(d, *hidden, A)`` for the per-action head."""
    if head == ACTION_INPUT:
        return (state_dim + 1, *hidden, 1)
    return (state_dim, *hidden, n_actions)


def layer_views(
    sizes: Sequence[int], flat: torch.Tensor
) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Per-layer ``(in, out)`` weight and ``(out,)`` bias views into a flat parameter vector, laid
    out ``W_0, b_0, W_1, b_1, ...`` (each ``W_l`` row-major): the layout the compiled kernels
    index (:mod:`qmax.compiled.kernels`: ``o_b1 = n_in n_h``, ``o_w2 = o_b1 + n_h``, ...)."""
    weights, biases, o = [], [], 0
    for i, j in zip(sizes[:-1], sizes[1:], strict=True):
        weights.append(flat[o : o + i * j].view(i, j))
        o += i * j
        biases.append(flat[o : o + j])
        o += j
    return weights, biases


def linear_init(shape: Sequence[int], fan_in: int, generator: torch.Generator) -> torch.Tensor:
    """``nn.Linear``'s default initialisation of a weight or a bias, ``U(-1/sqrt(fan_in),
    1/sqrt(fan_in))``, drawn from ``generator`` in float64: ``(2 u - 1) / sqrt(fan_in)``,
    ``u ~ U(0, 1)`` (the learned model's members are initialised by it too)."""
    bound = 1.0 / math.sqrt(fan_in)
    return (torch.rand(shape, generator=generator, dtype=torch.float64) * 2 - 1) * bound


def layer_keys(layer: int) -> tuple[str, str]:
    """Layer ``l``'s ``state_dict`` keys: those of the ``2 l``-th module of the equivalent
    ``nn.Sequential(Linear, act, ..., Linear)`` (its weight stored ``(out, in)``)."""
    return f"{2 * layer}.weight", f"{2 * layer}.bias"


def state_layers(state: Mapping[str, torch.Tensor]) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """``[(W_l (in, out), b_l (out,))]`` from a ``state_dict``'s layers (:func:`layer_keys`), as
    contiguous float32 copies (the layout the network computes with); ValueError if the tensors
    are not the layers of an MLP."""
    layers, k = [], 0
    while layer_keys(k)[0] in state:
        w_key, b_key = layer_keys(k)
        w, b = state[w_key], state.get(b_key)
        if w.dim() != 2 or b is None or b.shape != (w.shape[0],):
            raise ValueError(
                f"checkpoint layer {2 * k}: weight {tuple(w.shape)} and bias "
                f"{None if b is None else tuple(b.shape)} are not a Linear layer's"
            )
        if layers and layers[-1][0].shape[1] != w.shape[1]:
            raise ValueError(
                f"checkpoint layer {2 * k}: {w.shape[1]} inputs after a layer of "
                f"{layers[-1][0].shape[1]} outputs"
            )
        layers.append((w.T.to(DTYPE).contiguous(), b.to(DTYPE).contiguous()))
        k += 1
    if not layers:
        raise ValueError(f"checkpoint has no layer '0.weight' (keys: {sorted(state)})")
    return layers


def q_values_of(
    s32: torch.Tensor,
    weights: list[torch.Tensor],
    biases: list[torch.Tensor],
    activation: str,
    per_action: bool,
    n_actions: int,
    shift: torch.Tensor | None,
    scale: torch.Tensor | None,
    out_scale: float,
    one: float = 1.0,
) -> torch.Tensor:
    """``Q(s, a)`` for every action: float32 states (N, d) -> (N, A), for layers ``W_l`` (in, out),
    ``b_l`` (out,), and a normaliser's ``shift``, ``scale`` (d + 1,) and ``out_scale`` (``None``:
    none). :meth:`QNetwork.q_values` and the exported controller
    (:class:`qmax.interop.export.Controller`, compiled by TorchScript) both compute with it.

    Action-input head: the first layer is shared, ``base = b_0 + x_s W_0[:d]`` once, then
    ``h_a = base + x_a W_0[d]`` per action (``x_a = a``; normalised: ``x_s = (s - shift[:d])
    scale[:d]``, ``x_a = (a - shift[d]) scale[d]``), then ``h <- b_l + act(h) W_l`` for each
    later layer, batched over the actions. Per-action head: the MLP on ``x_s``, its A outputs
    the actions' values. Normalised, the output is multiplied by ``out_scale``.

    ``one`` (1) is the ``beta`` and ``alpha`` of every ``addmm``: passed as a value rather than
    written as a constant, because TorchScript's optimiser decomposes an ``addmm`` with constant
    ``beta = alpha = 1`` into ``mm`` and ``add``, which BLAS rounds differently for a narrow
    matrix on some CPUs (AVX2): the exported controller passes a module attribute, so it computes
    exactly what this function computes eagerly."""
    d = s32.size(1)
    w0, b0 = weights[0], biases[0]
    if per_action:  # s -> (Q(s, 0), ..., Q(s, A-1))
        x = s32
        if shift is not None and scale is not None:
            x = (s32 - shift[:d]) * scale[:d]
        h = torch.addmm(b0, x, w0, beta=one, alpha=one)
        for layer in range(1, len(weights)):
            h = torch.addmm(
                biases[layer],
                activations.apply(h, activation, True),
                weights[layer],
                beta=one,
                alpha=one,
            )
        return h if shift is None else h * out_scale
    if shift is None or scale is None:
        base = torch.addmm(b0, s32, w0[:d], beta=one, alpha=one)  # (N, H)
        hs = [base]
        for a in range(1, n_actions):
            hs.append(base + a * w0[d])
        h = torch.stack(hs)  # (A, N, H)
    else:
        base = torch.addmm(b0, (s32 - shift[:d]) * scale[:d], w0[:d], beta=one, alpha=one)
        a_in = (torch.arange(n_actions, dtype=s32.dtype, device=s32.device) - shift[d]) * scale[d]
        h = torch.stack([base + a_in[a] * w0[d] for a in range(n_actions)])
    for layer in range(1, len(weights)):
        w = weights[layer]
        act = activations.apply(h, activation, True)
        h = torch.baddbmm(biases[layer], act, w.expand(n_actions, w.size(0), w.size(1)))
    q = h.squeeze(-1).t()  # (N, A)
    return q if shift is None else q * out_scale


@dataclass(frozen=True)
class Normalizer:
    """``network.normalize``: the MLP sees ``x' = (x - shift) * scale`` for ``x = [s, a]``
    and outputs ``Q / out_scale``. From the dataset: ``shift``, ``1 / scale`` are the state
    variables' mean and standard deviation, and ``(A - 1) / 2`` for the action input (which
    ``scale = 2 / (A - 1)`` maps to [-1, 1]); ``out_scale = max_t |r_t| / (1 - gamma)``, the
    largest return the rewards allow, fixed for the run (so warm starts see one scale).
    With ``network.head=per_action`` the action is not an input but the output's index: its
    column passes unchanged (shift 0, scale 1)."""

    shift: torch.Tensor  # (d + 1,) float32
    scale: torch.Tensor  # (d + 1,) float32
    out_scale: float

    KEYS = ("normalizer.shift", "normalizer.scale", "normalizer.out_scale")  # in a state_dict

    @classmethod
    def of(
        cls,
        s_t: torch.Tensor,
        r_t: torch.Tensor,
        n_actions: int,
        gamma: float,
        head: str = ACTION_INPUT,
    ) -> Normalizer:
        half = (n_actions - 1) / 2.0
        a_shift, a_scale = (half, 1.0 / half) if head == ACTION_INPUT else (0.0, 1.0)
        std = s_t.std(0).clamp_min(1e-12)
        shift = torch.cat((s_t.mean(0), torch.tensor([a_shift], dtype=s_t.dtype))).to(DTYPE)
        scale = torch.cat((1.0 / std, torch.tensor([a_scale], dtype=s_t.dtype))).to(DTYPE)
        horizon = 1.0 / (1.0 - gamma) if gamma < 1 else float(len(r_t))
        return cls(shift, scale, max(float(r_t.abs().max()), 1e-12) * horizon)

    def inputs(self, x: torch.Tensor) -> torch.Tensor:
        """``(x - shift) * scale``: (N, d + 1) float32."""
        return (x - self.shift) * self.scale

    def state(self) -> dict[str, torch.Tensor]:
        """Its entries of a network's ``state_dict`` (:data:`KEYS`): copies."""
        tensors = (self.shift.clone(), self.scale.clone(), torch.tensor(self.out_scale))
        return dict(zip(self.KEYS, tensors, strict=True))

    @classmethod
    def from_state(cls, state: Mapping[str, torch.Tensor]) -> Normalizer | None:
        """The normalizer a ``state_dict`` holds (None: it has none)."""
        shift, scale, out_scale = cls.KEYS
        if shift not in state:
            return None
        return cls(
            state[shift].to(DTYPE).clone(), state[scale].to(DTYPE).clone(), float(state[out_scale])
        )


class QNetwork:
    """``Q(s, a)`` for ``n_actions`` actions ``a = 0 .. A-1`` as an MLP, with one of two heads:

    * ``action_input`` (the paper's): input ``[s, a]`` (d + 1 inputs, the action index as a
      number), one output;
    * ``per_action``: input ``s`` (d inputs), ``A`` outputs, ``Q(s, a)`` the ``a``-th (the DQN
      head: actions share the hidden layers but no input, so nothing forces their values to
      move together).

    Every method that takes network inputs takes ``x = [s, a]`` (N, d + 1) for both heads; the
    ``per_action`` head reads the action column as the output's index.

    Layer ``l`` computes ``h_{l+1} = act(h_l W_l + b_l)`` (no activation on the last layer),
    with ``W_l`` stored as ``(in, out)``. With a :class:`Normalizer` (``network.normalize``),
    the state-level methods (:meth:`q_values`, :meth:`greedy`, :meth:`max_q`) standardise the
    inputs and rescale the output; ``__call__`` and the training methods see the MLP's own
    (already normalised) inputs and outputs, which is what the fit regresses.
    """

    normalizer: Normalizer | None = None

    def __init__(
        self,
        hidden: Sequence[int],
        activation: str,
        generator: torch.Generator,
        *,
        state_dim: int,
        n_actions: int,
        head: str = ACTION_INPUT,
    ):
        if head not in HEADS:
            raise ValueError(f"network.head must be one of {list(HEADS)}, got {head!r}")
        if activation not in ACTIVATIONS:
            raise ValueError(
                f"network.activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}"
            )
        if n_actions < 2:
            raise ValueError(f"a Q-network needs at least 2 actions, got {n_actions}")
        self.hidden = tuple(int(h) for h in hidden)
        self.activation = str(activation)
        self.state_dim = int(state_dim)
        self.n_actions = int(n_actions)
        self.head = head
        self.sizes = layer_sizes(self.state_dim, self.n_actions, self.hidden, head)
        n = sum(i * o + o for i, o in zip(self.sizes[:-1], self.sizes[1:], strict=True))
        self.flat = torch.empty(n, dtype=DTYPE)
        self.weights, self.biases = self.views(self.flat)
        for w, b in zip(self.weights, self.biases, strict=True):
            w.copy_(linear_init(w.shape, w.shape[0], generator))
            b.copy_(linear_init(b.shape, w.shape[0], generator))

    def views(self, flat: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Per-layer ``(in, out)`` weight and ``(out,)`` bias views into a flat vector
        (:func:`layer_views`)."""
        return layer_views(self.sizes, flat)

    # -- evaluation -------------------------------------------------------------------------
    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """``Q`` on inputs ``x = [s, a]``: (N, d + 1) float32 -> (N,)."""
        return self.forward_train(x)[-1].squeeze(-1)

    def q_values(self, s: torch.Tensor) -> torch.Tensor:
        """``Q(s, a)`` for every action: (N, d) -> (N, A) float32 (:func:`q_values_of`).

        The first layer is shared: ``s W_s + b`` once, plus ``a * w_a`` for a = 0 .. A-1.
        """
        norm = self.normalizer
        return q_values_of(
            s.to(DTYPE), self.weights, self.biases, self.activation, self.head == PER_ACTION,
            self.n_actions, None if norm is None else norm.shift,
            None if norm is None else norm.scale, 1.0 if norm is None else norm.out_scale,
        )  # fmt: skip

    def greedy(self, s: torch.Tensor) -> torch.Tensor:
        """``pi(s) = argmax_a Q(s, a)``, ties to the lowest action: (N, d) -> (N,) int64."""
        return greedy_actions(self.q_values(s))

    def max_q(self, s: torch.Tensor) -> torch.Tensor:
        """``max_a Q(s, a)``: (N, d) -> (N,) float32."""
        return self.q_values(s).amax(dim=1)

    # -- training ---------------------------------------------------------------------------
    def forward_train(
        self, x: torch.Tensor, flat: torch.Tensor | None = None
    ) -> list[torch.Tensor]:
        """The layers' inputs and the output for ``x = [s, a]`` (B, d + 1): ``acts[l]`` is layer
        ``l``'s input (``acts[0]``: ``x`` itself, or ``s`` for the per-action head), and the last
        entry is Q (B, 1); the per-action head also keeps its (B, A) outputs and the action
        index (B, 1) before it, for :meth:`backward`."""
        weights, biases = (self.weights, self.biases) if flat is None else self.views(flat)
        acts = [x if self.head == ACTION_INPUT else x[:, : self.state_dim]]
        last = len(weights) - 1
        for layer, (w, b) in enumerate(zip(weights, biases, strict=True)):
            h = torch.addmm(b, acts[-1], w)
            if layer < last:
                h = activations.apply(h, self.activation, inplace=True)
            acts.append(h)
        if self.head == PER_ACTION:
            index = x[:, self.state_dim :].long()
            acts += [index, acts[-1].gather(1, index)]
        return acts

    def backward(
        self,
        acts: list[torch.Tensor],
        d_out: torch.Tensor,
        grad_w: list[torch.Tensor],
        grad_b: list[torch.Tensor],
    ) -> None:
        """Write ``dL/dW_l``, ``dL/db_l`` into the given views, from ``d_out = dL/dQ`` (B, 1)
        (per-action head: into the logged action's output, the others' gradients being 0)."""
        d = d_out
        if self.head == PER_ACTION:
            index = acts[-2]
            d = torch.zeros_like(acts[-3]).scatter_(1, index, d_out)
        for layer in range(len(self.weights) - 1, -1, -1):
            torch.mm(acts[layer].T, d, out=grad_w[layer])
            torch.sum(d, 0, out=grad_b[layer])
            if layer > 0:
                d = activations.grad_(
                    torch.mm(d, self.weights[layer].T), acts[layer], self.activation
                )

    # -- persistence ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, torch.Tensor]:
        """Keys and shapes of ``to_module().state_dict()`` (:func:`layer_keys`: ``"{2l}.weight"`` is
        (out, in)); with a normalizer also ``normalizer.shift``, ``normalizer.scale`` (d + 1,) and
        ``normalizer.out_scale`` (), so that a checkpoint is the whole function."""
        out = {}
        for layer, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            w_key, b_key = layer_keys(layer)
            out[w_key] = w.T.clone()
            out[b_key] = b.clone()
        if self.normalizer is not None:
            out.update(self.normalizer.state())
        return out

    def load_state_dict(self, state: Mapping[str, torch.Tensor]) -> None:
        layers = state_layers(state)
        for w, b, (w_s, b_s) in zip(self.weights, self.biases, layers, strict=True):
            w.copy_(w_s)
            b.copy_(b_s)
        self.normalizer = Normalizer.from_state(state)

    def to_module(self) -> torch.nn.Sequential:
        """The MLP as a plain ``nn.Module`` (input (N, d + 1), output (N, 1); per-action head:
        input (N, d), output (N, A); with a normalizer, its normalised input and output)."""
        layers: list[torch.nn.Module] = []
        for i, o in zip(self.sizes[:-1], self.sizes[1:], strict=True):
            layers += [torch.nn.Linear(i, o), ACTIVATIONS[self.activation].module()]
        module = torch.nn.Sequential(*layers[:-1])
        module.load_state_dict(
            {k: v for k, v in self.state_dict().items() if k not in Normalizer.KEYS}
        )
        return module


def inputs(s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """Network inputs ``[s, a]``: (N, d), (N,) -> (N, d + 1) float32."""
    return torch.cat((s.to(DTYPE), a.to(DTYPE).unsqueeze(-1)), dim=-1)


def greedy_actions(q: torch.Tensor) -> torch.Tensor:
    """``argmax_a q[:, a]`` with ties to the lowest index: (N, A) -> (N,) int64."""
    return q.argmax(dim=1)  # torch returns the first maximal index


def action_gap(q: torch.Tensor) -> torch.Tensor:
    """Gap between the two largest Q-values of each row: (N, A) -> (N,) (``|Q1 - Q0|`` for A = 2)."""
    top = q.topk(2, dim=1).values
    return top[:, 0] - top[:, 1]


def average(nets: Sequence[QNetwork]) -> QNetwork:
    """The mean of one-hidden-layer Q-networks as one network (``network.average``):
    ``(1/k) sum_j Q_j = sum_j act(x W1_j + b1_j) (w2_j / k) + mean_j b2_j``, i.e. their hidden
    units side by side (k H of them) with output weights divided by k. One network: itself."""
    if len(nets) == 1:
        return nets[0]
    first, k = nets[0], len(nets)
    if any(len(n.hidden) != 1 for n in nets):
        raise ValueError("network.average needs networks with one hidden layer")
    out = QNetwork(
        (sum(n.hidden[0] for n in nets),), first.activation, torch.Generator(),
        state_dim=first.state_dim, n_actions=first.n_actions, head=first.head,
    )  # fmt: skip
    (w1, w2), (b1, b2) = out.weights, out.biases
    w1.copy_(torch.cat([n.weights[0] for n in nets], dim=1))
    b1.copy_(torch.cat([n.biases[0] for n in nets]))
    w2.copy_(torch.cat([n.weights[1] for n in nets], dim=0) / k)
    b2.copy_(torch.stack([n.biases[1] for n in nets]).mean(0))
    out.normalizer = first.normalizer
    return out
