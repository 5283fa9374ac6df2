"""qmax.method.optim: Adam is torch.optim.Adam bit for bit; early stopping on hand-made validation
curves (per member, best parameters restored)."""

import pytest
import torch

from qmax.method.optim import TORCH_BETAS, TORCH_EPS, Adam, early_stopping


@pytest.mark.parametrize(
    ("lr", "betas", "eps"), [(0.01, (0.9, 0.999), 1e-8), (3e-4, (0.5, 0.9), 1e-6)]
)
def test_adam_is_torch_adam_bit_for_bit(lr, betas, eps):
    g = torch.Generator().manual_seed(0)
    shapes = [(3, 5, 7), (3, 1, 7), (41,)]
    ours = [torch.randn(s, generator=g) for s in shapes]
    theirs = [p.clone().requires_grad_(True) for p in ours]
    adam = Adam(ours, lr=lr, betas=betas, eps=eps)
    opt = torch.optim.Adam(theirs, lr=lr, betas=betas, eps=eps)
    for _ in range(300):
        grads = [
            torch.randn(s, generator=g) * 10 ** float(torch.randint(-4, 3, (), generator=g))
            for s in shapes
        ]
        for p, gr in zip(theirs, grads, strict=True):
            p.grad = gr.clone()
        opt.step()
        adam.step(grads)
    assert adam.t == 300
    for a, b in zip(ours, theirs, strict=True):
        assert torch.equal(a, b.detach())


def test_torch_defaults_are_torch_adams():
    opt = torch.optim.Adam([torch.zeros(1, requires_grad=True)])
    assert (opt.defaults["betas"], opt.defaults["eps"]) == (TORCH_BETAS, TORCH_EPS)


def test_early_stopping_per_member_restores_each_best():
    # member 0 improves at epochs 1 and 3, then stalls; member 1 never improves on the start
    curves = torch.tensor(
        [
            [5.0, 4.0, 4.5, 3.0, 3.5, 3.2, 3.1, 3.0, 9.0],
            [1.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0],
        ]
    ).T  # (epochs + 1, E)
    p = torch.zeros(2, 3)
    state = {"epoch": 0}

    def run_epoch():
        state["epoch"] += 1
        p.fill_(float(state["epoch"]))  # parameters that name the epoch they come from

    out = early_stopping([p], run_epoch, lambda: curves[state["epoch"]], patience=3, max_epochs=8)
    assert out.best_epoch.tolist() == [3, 0]
    assert out.best_val.tolist() == [3.0, 1.0]
    assert out.epochs == 6  # member 0 stops at 3 + 3 (member 1 at 0 + 3, still trained)
    assert p[:, 0].tolist() == [3.0, 0.0] and torch.equal(out.best[0], p)


def test_early_stopping_one_model_and_the_epoch_cap():
    flat = torch.zeros(4)
    vals = iter([3.0, 2.0, 1.0, 0.5])

    def run_epoch():
        flat.add_(1.0)

    out = early_stopping(
        [flat.unsqueeze(0)], run_epoch, lambda: torch.tensor([next(vals)]), patience=1, max_epochs=3
    )
    assert (out.epochs, int(out.best_epoch[0])) == (3, 3)
    assert flat.tolist() == [3.0] * 4
    with pytest.raises(ValueError, match="patience"):
        early_stopping(
            [flat.unsqueeze(0)], run_epoch, lambda: torch.zeros(1), patience=0, max_epochs=1
        )
