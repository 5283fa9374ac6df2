"""The batched ensemble of MLPs and the termination classifier (their forward passes and state)."""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass

import torch

from qmax.method import activations
from qmax.method.networks import linear_init
from qmax.models.learned.angles import features
from qmax.models.learned.settings import ACTIVATIONS, DTYPE

log = logging.getLogger(__name__)


# -- the batched ensemble -----------------------------------------------------------------------
@dataclass(frozen=True)
class Normaliser:
    """Standardisation of inputs ``[s, a]`` and outputs ``[delta (, r)]``, from the training part."""

    x_mean: torch.Tensor  # (d + 1,) float64
    x_std: torch.Tensor  # (d + 1,)
    y_mean: torch.Tensor  # (out,) float64
    y_std: torch.Tensor  # (out,)


class Ensemble:
    """``E`` MLPs as one batched network: ``W_l`` (E, in, out), ``b_l`` (E, 1, out), float32.
    ``periodic``: the state columns that enter as ``(sin, cos)`` (:mod:`.angles`; () : none)."""

    def __init__(
        self,
        weights: list[torch.Tensor],
        biases: list[torch.Tensor],
        activation: str,
        norm: Normaliser,
        periodic: tuple[int, ...] = (),
    ):
        self.weights, self.biases = weights, biases
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {list(ACTIVATIONS)}, got {activation!r}")
        self.activation = activation
        self.norm = norm
        self.periodic = tuple(periodic)
        self.members = weights[0].shape[0]
        self.outputs = weights[-1].shape[-1]

    @staticmethod
    def init(
        members: int, sizes: tuple[int, ...], generator: torch.Generator
    ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """nn.Linear's initialisation, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), for every member
        (:func:`qmax.method.networks.linear_init`: each layer's weights, then its biases)."""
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
            [w[sl] for w in self.weights], [b[sl] for b in self.biases], self.activation,
            self.norm, self.periodic,
        )  # fmt: skip

    def standardise_inputs(self, s_t: torch.Tensor, a_t: torch.Tensor) -> torch.Tensor:
        """``z_x = ([f(s_t), a_t] - mu_x) / sigma_x`` (``f``: :func:`.angles.features`, the
        identity without periodic columns): (N, d), (N,) -> (N, d + P + 1) float32."""
        x = torch.cat((features(s_t, self.periodic), a_t.to(s_t.dtype).unsqueeze(-1)), dim=-1)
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
            **({"periodic": list(self.periodic)} if self.periodic else {}),
        }

    @classmethod
    def from_state(cls, state: dict) -> Ensemble:
        return cls(
            state["weights"], state["biases"], state["activation"], Normaliser(**state["norm"]),
            tuple(state.get("periodic", ())),
        )  # fmt: skip


# -- the termination classifier -----------------------------------------------------------------
class TerminationClassifier:
    """``terminal(s) = f(z_s) > 0`` with ``z_s = (s - mu_s) / sigma_s``: the MLP ``f`` is a
    one-member :class:`Ensemble` with one output, the logit of ``p(terminal | s)``."""

    def __init__(self, net: Ensemble):
        self.net = net

    def logits(self, s: torch.Tensor) -> torch.Tensor:
        """``f(z_s)``: (N, d) float64 -> (N,) float32 (periodic columns as sin, cos)."""
        x = features(s, self.net.periodic)
        z = ((x - self.net.norm.x_mean) / self.net.norm.x_std).to(DTYPE)
        return self.net.forward(z)[0, :, 0]

    def __call__(self, s: torch.Tensor) -> torch.Tensor:
        """Whether each state is terminal (``p > 1/2``): (N, d) -> (N,) bool."""
        return self.logits(s) > 0

    def state(self) -> dict:
        return self.net.state()

    @classmethod
    def from_state(cls, state: dict) -> TerminationClassifier:
        return cls(Ensemble.from_state(state))
