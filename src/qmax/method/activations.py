"""The hidden-layer activations of every MLP in qmax, defined once.

One row per activation (:data:`TABLE`): its equation, its ``torch.nn`` module (the layer of
the equivalent plain-PyTorch ``nn.Sequential``) and its code in the compiled kernels; and
two functions that every torch path calls: :func:`apply` (the forward, also inside the
exported TorchScript controller) and :func:`grad_` (the backward of the hand-written fit).

* ``relu(z) = max(z, 0)``, ``relu'(z) = 1[z > 0]`` (read from the output: ``1[h > 0]``);
* ``tanh(z)``, ``tanh'(z) = 1 - h^2``;
* ``silu(z) = z sigmoid(z)`` (the learned model's members only: its fit uses autograd).

The Q-network takes :data:`qmax.choices.ACTIVATIONS` (relu, tanh: those the compiled kernels
and the hand-written backward have), the learned model :data:`qmax.choices.MODEL_ACTIVATIONS`.
The kernels (:mod:`qmax.compiled.kernels`) generate the same two functions as float32 source text
(``_activation``, and the ``dz`` of the fit); :attr:`Activation.kernel` is the code that
selects them.

(No ``from __future__ import annotations``: :func:`apply` is compiled by TorchScript.)
"""

from dataclasses import dataclass

import torch

from qmax import choices


@dataclass(frozen=True)
class Activation:
    name: str
    equation: str
    module: type  # the torch.nn layer: nn.Sequential(Linear, module(), ..., Linear)
    kernel: int  # the compiled kernels' code (-1: no kernel, no hand-written backward)


TABLE = {
    a.name: a
    for a in (
        Activation("relu", "max(z, 0)", torch.nn.ReLU, 0),
        Activation("tanh", "tanh(z)", torch.nn.Tanh, 1),
        Activation("silu", "z sigmoid(z)", torch.nn.SiLU, -1),
    )
}
RELU, TANH = TABLE["relu"].kernel, TABLE["tanh"].kernel  # the kernels' codes
Q_NETWORK = {name: TABLE[name] for name in choices.ACTIVATIONS}  # network.activation
MODEL = {name: TABLE[name] for name in choices.MODEL_ACTIVATIONS}  # dynamics.activation
KERNEL = {a.name: a.kernel for a in TABLE.values() if a.kernel >= 0}  # name -> kernel code


def apply(h: torch.Tensor, name: str, inplace: bool = False) -> torch.Tensor:
    """``act(h)`` elementwise; ``inplace``: into ``h`` (a fresh tensor no autograd graph needs)."""
    if name == "relu":
        return torch.relu_(h) if inplace else torch.relu(h)
    if name == "tanh":
        return torch.tanh_(h) if inplace else torch.tanh(h)
    if name == "silu":
        return torch.nn.functional.silu(h, inplace)
    raise ValueError("unknown activation " + name)


def grad_(d: torch.Tensor, h: torch.Tensor, name: str) -> torch.Tensor:
    """``d <- d * act'(z)`` given the activation's output ``h = act(z)`` (relu: ``1[h > 0]``,
    tanh: ``1 - h^2``), in place where the op allows."""
    if name == "relu":
        return torch.ops.aten.threshold_backward(d, h, 0.0)
    if name == "tanh":
        return d.mul_(1.0 - h.square())
    raise ValueError(f"no hand-written backward for activation {name!r} (relu, tanh have one)")


if tuple(TABLE) != choices.MODEL_ACTIVATIONS or not set(choices.ACTIVATIONS) <= set(KERNEL):
    raise ImportError("qmax.method.activations.TABLE and qmax.choices disagree on the activations")
