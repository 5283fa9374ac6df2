"""qmax.learned_kernels: the compiled rollout of the learned ensemble's mean against the torch
path (LearnedModel.rollout_values), and the one rule that chooses it (qmax.backends)."""

import tempfile

import pytest
import torch

from qmax import backends, data, learned
from qmax.envs import cartpole
from qmax.networks import QNetwork, action_gap

ENV = cartpole.ENV
SIZE = 2000
FIT = learned.EnsembleSettings(
    members=3, hidden=(64, 64), activation="silu", lr=3e-3, batch_size=128, max_epochs=8,
    patience=10, val_fraction=0.2, reward="known", termination="known", seed=0,
)  # fmt: skip
MEAN = learned.UseSettings(members_use="mean", pessimism="none", penalty=0.0, error_horizon=10)
HORIZON, GAMMA = 60, 0.99
TIE = 1e-5  # |Q(s, 1) - Q(s, 0)| below this along a torch trajectory: a near-tie row


@pytest.fixture(scope="module")
def small_data() -> data.Transitions:
    return data.load_or_collect(ENV, tempfile.mkdtemp(), SIZE, 0)


@pytest.fixture(scope="module", params=["silu", "relu", "tanh"])
def ensemble(request, small_data):
    fit = learned.EnsembleSettings(**{**FIT.__dict__, "activation": request.param})
    return learned.fit_ensemble(small_data, fit)[0]


def model_of(ens, use=MEAN, seed=0, reward="known", classifier=None) -> learned.LearnedModel:
    return learned.LearnedModel(
        ens, use, ENV, reward=reward, generator=torch.Generator().manual_seed(seed),
        classifier=classifier,
    )  # fmt: skip


def q_net(head: str, normalize: bool) -> QNetwork:
    net = QNetwork((64,), "relu", torch.Generator().manual_seed(3), state_dim=4, n_actions=2,
                   head=head)  # fmt: skip
    if normalize:
        from qmax.networks import Normalizer

        shift = torch.tensor([0.1, -0.2, 0.01, 0.05, 0.5], dtype=torch.float32)
        scale = torch.tensor([1.5, 0.8, 9.0, 2.0, 2.0], dtype=torch.float32)
        net.normalizer = Normalizer(shift=shift, scale=scale, out_scale=3.0)
    return net


# f(s) = theta + 0.5 theta_dot + 0.05 x_dot: push toward the side the pole falls to
F = torch.tensor([0.0, 0.05, 1.0, 0.5])


def balancing_net(head: str = "action_input", big: float = 10.0) -> QNetwork:
    """A one-hidden-layer Q-network whose greedy action is ``1[f(s) > 0]``: the action-input
    head ``Q(s, a) = relu(f + big a) - relu(big a - f)`` (``Q(s, 1) - Q(s, 0) = f`` while
    ``|f| < big``), the per-action head ``Q(s, 1) = relu(f) - relu(-f) = f``, ``Q(s, 0) = 0``;
    the other hidden units are 0."""
    net = QNetwork((64,), "relu", torch.Generator().manual_seed(3), state_dim=4, n_actions=2,
                   head=head)  # fmt: skip
    (w1, w2), (b1, b2) = net.weights, net.biases
    for t in (w1, w2, b1, b2):
        t.zero_()
    w1[:4, 0], w1[:4, 1] = F, -F
    if head == "action_input":
        w1[4, 0], w1[4, 1] = big, big
        w2[0, 0], w2[1, 0] = 1.0, -1.0
    else:
        w2[0, 1], w2[1, 1] = 1.0, -1.0
    return net


def start_states(d: data.Transitions, n: int = 400) -> torch.Tensor:
    """Data states (next states that are not terminal) and random states near the upright."""
    g = torch.Generator().manual_seed(5)
    rand = (torch.rand((n, 4), generator=g, dtype=torch.float64) * 2 - 1) * torch.tensor(
        [1.0, 1.0, 0.1, 0.5], dtype=torch.float64
    )
    return torch.cat((d.s_tp1[~d.terminal_t][:n], rand))


def near_tie_rows(model, net, s_0, horizon) -> torch.Tensor:
    """Rows whose torch trajectory meets a greedy near-tie (|Q gap| < TIE) in its first
    ``horizon`` steps (before it terminates): (N,) bool."""
    n = s_0.shape[0]
    tie = torch.zeros(n, dtype=torch.bool)
    alive = torch.arange(n)
    s = s_0
    for _ in range(horizon):
        if alive.numel() == 0:
            break
        tie[alive] |= action_gap(net.q_values(s)) < TIE
        tr = model(s, net.greedy(s))
        keep = ~tr.terminal_t
        alive, s = alive[keep], tr.s_tp1[keep]
    return tie


NETS = {
    "random": lambda: q_net("action_input", False),
    "random_per_action": lambda: q_net("per_action", False),
    "random_normalised": lambda: q_net("action_input", True),
    "balancing": lambda: balancing_net("action_input"),
    "balancing_per_action": lambda: balancing_net("per_action"),
}


@pytest.mark.parametrize("which", list(NETS))
def test_compiled_values_equal_torch_where_no_near_tie(ensemble, small_data, which):
    model = model_of(ensemble)
    net = NETS[which]()
    assert backends.compiled_rollouts(net, model, "numba")
    s_0 = start_states(small_data)
    torch_v = model.rollout_values(net.greedy, s_0, HORIZON, GAMMA)
    compiled = backends.rollout_values(model, net, s_0, HORIZON, GAMMA, "numba")
    assert compiled.dtype == torch.float64 and compiled.shape == torch_v.shape
    tie = near_tie_rows(model, net, s_0, HORIZON)
    assert int(tie.sum()) <= 0.05 * len(s_0), int(tie.sum())  # rare
    clear = ~tie
    diff = (compiled - torch_v)[clear].abs()
    print(
        f"{which} {ensemble.activation}: near-tie rows {int(tie.sum())}/{len(s_0)}, "
        f"max |diff| {float(diff.max()):.3g}, max |v| {float(torch_v.abs().max()):.3g}, "
        f"rows differing beyond 1e-4 (all rows) {int(((compiled - torch_v).abs() > 1e-4).sum())}"
    )
    # float32 network arithmetic in another summation order, over up to 60 steps (measured:
    # ~1e-6 for the random nets, <= 2e-4 of values ~45 for the balancing ones)
    assert float(diff.max()) < 2e-5 * (1 + float(torch_v.abs().max())), float(diff.max())
    # a row's value does not depend on the other rows beyond rounding (BLAS's products may
    # block a 7-row matrix differently from a 512-row one); the tie rows aside
    alone = backends.rollout_values(model, net, s_0[:7], HORIZON, GAMMA, "numba")
    assert torch.allclose(alone[clear[:7]], compiled[:7][clear[:7]], rtol=0, atol=1e-4)
    assert backends.rollout_values(model, net, s_0[:0], HORIZON, GAMMA, "numba").shape == (0,)


def test_one_member_and_five(ensemble, small_data):
    """Any member count: one member (a slice of the fitted ones) and five (repeated members)."""
    net = balancing_net()
    s_0 = start_states(small_data, 200)
    for idx in ([1], [0, 1, 2, 1, 0]):
        ens = learned.Ensemble([w[idx] for w in ensemble.weights],
                               [b[idx] for b in ensemble.biases], ensemble.activation,
                               ensemble.norm)  # fmt: skip
        model = model_of(ens)
        want = model.rollout_values(net.greedy, s_0, HORIZON, GAMMA)
        got = backends.rollout_values(model, net, s_0, HORIZON, GAMMA, "numba")
        clear = ~near_tie_rows(model, net, s_0, HORIZON)
        assert float(clear.double().mean()) > 0.95
        assert float((got - want)[clear].abs().max()) < 2e-5 * (1 + float(want.abs().max()))


def test_one_step_and_terminal_reward_counts(ensemble, small_data):
    """K = 1: exactly the reward of the predicted transition; a start row that steps into a
    terminal state keeps that reward and nothing after it."""
    model = model_of(ensemble)
    net = q_net("action_input", False)
    s_0 = start_states(small_data, 100)
    tr = model(s_0, net.greedy(s_0))
    one = backends.rollout_values(model, net, s_0, 1, GAMMA, "numba")
    assert torch.allclose(one, tr.r_t, rtol=0, atol=1e-5)
    far = s_0.clone()
    far[:, 2] = 0.4  # past the pole's bound: the first predicted state is terminal
    tr = model(far, net.greedy(far))
    assert bool(tr.terminal_t.all())
    v = backends.rollout_values(model, net, far, 50, GAMMA, "numba")
    assert torch.allclose(v, tr.r_t, rtol=0, atol=1e-5)


def test_the_rule_compiles_only_the_default_use(ensemble, small_data):
    net = q_net("action_input", False)
    assert model_of(ensemble).kernels
    assert model_of(ensemble).episode_kernels  # episodes, model_survival: the same case
    assert backends.compiled_episodes(net, model_of(ensemble), "numba")
    assert not backends.compiled_episodes(net, model_of(ensemble), "torch")
    assert not backends.compiled_rollouts(net, model_of(ensemble), "torch")
    deep = QNetwork((16, 16), "relu", torch.Generator().manual_seed(3), state_dim=4, n_actions=2)
    assert not backends.compiled_rollouts(deep, model_of(ensemble), "numba")
    others = [
        learned.UseSettings("random_step", "none", 0.0, 10),
        learned.UseSettings("random_rollout", "none", 0.0, 10),
        learned.UseSettings("mean", "penalty", 1.0, 10),
        learned.UseSettings("mean", "min_members", 0.0, 10),
    ]
    assert not backends.compiled_episodes(deep, model_of(ensemble), "numba")
    for use in others:
        assert not model_of(ensemble, use).kernels, use
        assert not model_of(ensemble, use).episode_kernels, use
        assert not backends.compiled_rollouts(net, model_of(ensemble, use), "numba")
        assert not backends.compiled_episodes(net, model_of(ensemble, use), "numba")
    for model in (model_of(ensemble, reward="learned"),
                  model_of(ensemble, classifier=lambda s: s[:, 0] > 10)):  # fmt: skip
        assert not model.kernels and not model.episode_kernels
    with pytest.raises(ValueError, match="no compiled rollout"):
        model_of(ensemble, others[0]).compiled_rollouts(net, start_states(small_data, 5), 5, GAMMA)
    with pytest.raises(ValueError, match="no compiled episodes"):
        model_of(ensemble, others[0]).compiled_episodes(net, start_states(small_data, 5), 5)


def test_random_step_stays_torch_with_its_numbers(ensemble, small_data):
    """``members_use=random_step``: the torch path, the same draws and numbers either backend."""
    net = q_net("action_input", False)
    use = learned.UseSettings("random_step", "none", 0.0, 10)
    s_0 = start_states(small_data, 200)
    a = backends.rollout_values(model_of(ensemble, use, seed=4), net, s_0, 30, GAMMA, "numba")
    b = model_of(ensemble, use, seed=4).rollout_values(net.greedy, s_0, 30, GAMMA)
    assert torch.equal(a, b)


# -- episodes (the evaluator's definition on the ensemble mean; model_survival) ----------------
EPISODE_FIT = learned.EnsembleSettings(**{**FIT.__dict__, "max_epochs": 30})  # a better model


@pytest.fixture(scope="module")
def episode_model(small_data) -> learned.LearnedModel:
    """A SiLU ensemble on which the balancing network keeps the pole up from most starts."""
    return model_of(learned.fit_ensemble(small_data, EPISODE_FIT)[0])


EPISODE_NETS = {"balancing": balancing_net, "failing": lambda: q_net("action_input", False)}


def torch_episodes(model, net, starts, steps):
    from qmax.evaluate import episode_lengths

    return episode_lengths(net.greedy, model.mean, starts, steps)


@pytest.mark.parametrize("which", list(EPISODE_NETS))
def test_compiled_episodes_equal_torch_over_a_short_horizon(episode_model, small_data, which):
    """20 steps: the same lengths and flags row for row (the ensemble of the rollout tests too)."""
    net = EPISODE_NETS[which]()
    starts = start_states(small_data)
    for model in (episode_model, model_of(episode_model.ens)):
        assert backends.compiled_episodes(net, model, "numba")
        lengths, flags = backends.episodes(model, net, starts, 20, "numba")
        want_lengths, want_flags = torch_episodes(model, net, starts, 20)
        assert lengths.dtype == torch.int64 and flags.dtype == torch.bool
        assert torch.equal(lengths, want_lengths) and torch.equal(flags, want_flags)
    assert 0 < int(flags.sum()) < len(starts) or which == "failing"
    empty = backends.episodes(episode_model, net, starts[:0], 20, "numba")
    assert empty[0].shape == (0,) and empty[1].shape == (0,)
    none = backends.episodes(episode_model, net, starts[:5], 0, "numba")
    assert torch.equal(none[0], torch.zeros(5, dtype=torch.int64)) and not bool(none[1].any())


def test_compiled_episodes_terminal_step_counts(episode_model, small_data):
    """A start whose first predicted state is terminal has length 1, terminated."""
    net = balancing_net()
    far = start_states(small_data, 50).clone()
    far[:, 2] = 0.4  # past the pole's bound
    lengths, flags = backends.episodes(episode_model, net, far, 100, "numba")
    assert torch.equal(lengths, torch.ones(len(far), dtype=torch.int64)) and bool(flags.all())


@pytest.mark.parametrize("which", list(EPISODE_NETS))
def test_compiled_episodes_agree_with_torch_over_thousands_of_steps(
    episode_model, small_data, which
):
    """2,000 steps: the learned mean's long episodes are chaotic in rounding (the compiled
    products sum in another order than torch's), so a long episode may end some steps apart or
    not at all. torch itself parts as much from torch with the members summed in reverse order
    (pure rounding): the compiled episodes differ from torch's in about as many rows, the
    success rates agree closely; the failing network's short episodes are the same."""
    net = EPISODE_NETS[which]()
    starts = start_states(small_data)
    steps = 2000
    lengths, flags = backends.episodes(episode_model, net, starts, steps, "numba")
    want_lengths, want_flags = torch_episodes(episode_model, net, starts, steps)
    ens = episode_model.ens
    rev = list(range(ens.members))[::-1]
    reversed_ens = learned.Ensemble([w[rev] for w in ens.weights], [b[rev] for b in ens.biases],
                                    ens.activation, ens.norm)  # fmt: skip
    ref_lengths, ref_flags = torch_episodes(model_of(reversed_ens), net, starts, steps)
    n = len(starts)
    rows = int((lengths != want_lengths).sum())
    flag_rows = int((flags != want_flags).sum())
    ref_rows = int((ref_lengths != want_lengths).sum())
    ref_flag_rows = int((ref_flags != want_flags).sum())
    survived = float((~want_flags).double().mean())
    print(f"{which}: {rows}/{n} lengths and {flag_rows}/{n} flags differ from torch (torch with "
          f"the members reversed: {ref_rows} and {ref_flag_rows}); torch survival "
          f"{survived:.4f}, compiled {float((~flags).double().mean()):.4f}")  # fmt: skip
    if which == "failing":
        assert float(want_lengths.double().mean()) < 20  # short episodes
        assert rows == 0 and flag_rows == 0
        return
    assert 0.2 < survived < 0.9  # a mix of long survivals and failures: a real test
    # measured: 72 and 4 of 800 rows (torch reversed: 58 and 2)
    assert rows <= 2 * ref_rows + 0.02 * n and rows <= 0.15 * n, (rows, ref_rows)
    assert flag_rows <= 2 * ref_flag_rows + 0.01 * n and flag_rows <= 0.04 * n, flag_rows
    assert abs(float(flags.double().mean()) - float(want_flags.double().mean())) <= 0.02
    # a row's episode does not depend on its block's other rows beyond rounding either
    alone = backends.episodes(episode_model, net, starts[:7], steps, "numba")
    assert int((alone[0] != lengths[:7]).sum()) <= 2


def test_model_survival_compiled_matches_torch(episode_model, small_data, monkeypatch):
    """``model_survival`` through :func:`qmax.backends.survival`: the compiled episodes of the
    ensemble mean against ``backend=torch`` (the same definition, the data's episode starts)."""
    from qmax import kernels

    starts = small_data.s_t[data.episode_starts(small_data)]
    assert len(starts) > 50

    def equations_kernel(*args):
        raise AssertionError("the equations' episode kernel on a learned model")

    monkeypatch.setattr(kernels, "episode_lengths", equations_kernel)
    for which, make in EPISODE_NETS.items():
        net = make()
        got = backends.survival(ENV, episode_model, net, starts, 2000, "numba")
        want = backends.survival(ENV, episode_model, net, starts, 2000, "torch")
        print(
            f"{which}: model_survival compiled {got:.4f}, torch {want:.4f} ({len(starts)} starts)"
        )
        assert abs(got - want) <= 0.03, (which, got, want)
        short = backends.survival(ENV, episode_model, net, starts, 20, "numba")
        assert short == backends.survival(ENV, episode_model, net, starts, 20, "torch")


def test_random_step_survival_stays_torch(ensemble, small_data):
    """A use without kernels: ``model_survival`` on the torch path (the mean steps either way)."""
    net = q_net("action_input", False)
    use = learned.UseSettings("random_step", "none", 0.0, 10)
    model = model_of(ensemble, use)
    assert not backends.compiled_episodes(net, model, "numba")
    starts = start_states(small_data, 50)
    got = backends.survival(ENV, model, net, starts, 40, "numba")
    want = backends.survival(ENV, model, net, starts, 40, "torch")
    assert got == want


def test_the_loop_logs_model_survival_on_the_compiled_path(small_data, monkeypatch):
    """A smoke ``dynamics=learned`` run (the default use): ``model_survival`` comes from the
    learned model's compiled episodes (its kernel called once an iteration, for ``eval.steps``
    steps; the equations' episode kernel is the simulator's evaluation's, not asked here)."""
    from conftest import typed_config
    from qmax import learned_kernels, loop

    calls = []
    real = learned_kernels.episode_lengths

    def counted(*args):
        calls.append(args[-1])
        return real(*args)

    monkeypatch.setattr(learned_kernels, "episode_lengths", counted)
    cfg = typed_config("experiment=smoke", "dynamics=learned", "iterations=2", "eval=none")
    settings = loop.Settings.of(cfg)
    ens, report, val_idx, _ = learned.fit_ensemble(small_data, EPISODE_FIT)
    model = learned.LearnedModel(
        ens, MEAN, ENV, reward="known", generator=torch.Generator().manual_seed(0),
        report=report, val_idx=val_idx,
    )  # fmt: skip
    results = loop.run_loop(small_data, settings, env=ENV, model=model)
    assert len(calls) == len(results) and set(calls) == {settings.eval.steps}
    assert all(0.0 <= r.metrics["model_survival"] <= 1.0 for r in results)
