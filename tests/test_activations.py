"""The one activation table: its forward is the torch.nn layer's, its backward autograd's, its
names qmax.choices'; and the one layer layout the kernels index."""

import pytest
import torch

from qmax import choices
from qmax.method import activations, networks


def test_the_tables_have_the_choices_names():
    assert tuple(activations.Q_NETWORK) == choices.ACTIVATIONS
    assert tuple(activations.MODEL) == choices.MODEL_ACTIVATIONS
    assert tuple(networks.ACTIVATIONS) == choices.ACTIVATIONS
    assert activations.KERNEL == {"relu": 0, "tanh": 1}


@pytest.mark.parametrize("name", choices.MODEL_ACTIVATIONS)
def test_apply_is_the_torch_nn_layer_bit_for_bit(name):
    h = torch.randn(50, 7, generator=torch.Generator().manual_seed(0)) * 4
    layer = activations.TABLE[name].module()
    assert torch.equal(activations.apply(h, name), layer(h))
    assert torch.equal(activations.apply(h.clone(), name, inplace=True), layer(h))


@pytest.mark.parametrize("name", choices.ACTIVATIONS)
def test_grad_is_autograds(name):
    g = torch.Generator().manual_seed(1)
    z = (torch.randn(40, 5, generator=g) * 3).requires_grad_(True)
    d = torch.randn(40, 5, generator=g)
    h = activations.apply(z, name)
    (expected,) = torch.autograd.grad(h, z, d)
    got = activations.grad_(d.clone(), h.detach(), name)
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="hand-written backward"):
        activations.grad_(d, h.detach(), "silu")


@pytest.mark.parametrize("head", choices.HEADS)
def test_layer_views_are_the_kernels_offsets(head):
    """A one-hidden-layer network's flat vector as the kernels index it: W1 (n_in, n_h) at 0,
    b1 at ``o_b1 = n_in n_h``, W2 (n_h, n_out) at ``o_w2 = o_b1 + n_h``, b2 at
    ``o_b2 = o_w2 + n_h n_out``."""
    d, n_a, n_h = 4, 3, 8
    sizes = networks.layer_sizes(d, n_a, (n_h,), head)
    n_in, n_out = sizes[0], sizes[-1]
    flat = torch.arange(float(n_in * n_h + n_h + n_h * n_out + n_out))
    (w1, w2), (b1, b2) = networks.layer_views(sizes, flat)
    o_b1 = n_in * n_h
    o_w2 = o_b1 + n_h
    o_b2 = o_w2 + n_h * n_out
    assert torch.equal(w1.flatten(), flat[:o_b1]) and torch.equal(b1, flat[o_b1:o_w2])
    assert torch.equal(w2.flatten(), flat[o_w2:o_b2]) and torch.equal(b2, flat[o_b2:])
    assert w1.shape == (n_in, n_h) and w2.shape == (n_h, n_out)
