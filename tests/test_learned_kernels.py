"""qmax.compiled.learned: the compiled rollouts and episodes of the learned ensemble (every member
use, both pessimisms, known or learned reward and termination, max
mode's early stop) against the torch path (LearnedModel.rollout_values), and the one rule that
chooses them (qmax.method.backends)."""

import dataclasses
import math
import tempfile

import pytest
import torch

from qmax import data
from qmax.envs import cartpole
from qmax.method import backends
from qmax.method.networks import QNetwork, action_gap
from qmax.models import learned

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
        from qmax.method.networks import Normalizer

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


def test_the_rule(ensemble, small_data):
    """Compiled: every member use but a random member per step (its draws are torch's; with
    ``min_members`` it is not used), with
    the env's known reward and termination or learned ones; episodes (the mean's) always."""
    net = q_net("action_input", False)
    assert model_of(ensemble).kernels and model_of(ensemble).episode_kernels
    assert backends.compiled_episodes(net, model_of(ensemble), "numba")
    assert not backends.compiled_episodes(net, model_of(ensemble), "torch")
    assert not backends.compiled_rollouts(net, model_of(ensemble), "torch")
    deep = QNetwork((16, 16), "relu", torch.Generator().manual_seed(3), state_dim=4, n_actions=2)
    assert not backends.compiled_rollouts(deep, model_of(ensemble), "numba")
    assert not backends.compiled_episodes(deep, model_of(ensemble), "numba")
    for use in USES.values():
        model = model_of(ensemble, use)
        assert model.kernels and model.episode_kernels, use
    # a known reward or termination needs the env's compiled twin
    blind = dataclasses.replace(ENV, jit_reward=None, jit_terminal=None)
    blind_model = learned.LearnedModel(ensemble, MEAN, blind, reward="known",
                                       generator=torch.Generator())  # fmt: skip
    assert not blind_model.episode_kernels and not blind_model.kernels
    with pytest.raises(ValueError, match="no compiled rollout"):
        blind_model.compiled_rollouts(net, start_states(small_data, 5), 5, GAMMA)


# -- every use, learned reward and termination, the early stop ---------------------------------
USES = {
    f"{m}/{p}": learned.UseSettings(m, p, 0.5 if p == "penalty" else 0.0, 10)
    for m in ("mean", "random_step", "random_rollout")
    for p in ("none", "penalty", "min_members")
}
LOGIT_TIE = 1e-4  # |f(z_s)| below this: a near-tie of the termination classifier


@pytest.fixture(scope="module")
def silu_ensemble(small_data):
    """The default activation's ensemble (the member uses' tests; the activations have theirs)."""
    return learned.fit_ensemble(small_data, FIT)[0]


@pytest.fixture(scope="module")
def learned_rt(small_data):
    """A SiLU ensemble that also predicts the reward, and the termination classifier."""
    fit = learned.EnsembleSettings(**{**FIT.__dict__, "reward": "learned",
                                      "termination": "learned", "max_epochs": 15})  # fmt: skip
    ens, _, _, classifier = learned.fit_ensemble(small_data, fit)
    r = small_data.r_t
    return ens, classifier, (float(r.min()), float(r.max()))


def models(kind, ensemble, learned_rt, use, seed=1):
    if kind == "known":
        return model_of(ensemble, use, seed)
    ens, classifier, reward_range = learned_rt
    return learned.LearnedModel(
        ens, use, ENV, reward="learned", generator=torch.Generator().manual_seed(seed),
        classifier=classifier, reward_range=reward_range,
    )  # fmt: skip


def tie_rows(model: learned.LearnedModel, net, s_0, horizon) -> torch.Tensor:
    """Rows whose torch trajectories (every member's for ``min_members``, the drawn member's
    for ``random_rollout``: the generator is left as it was) meet a greedy near-tie or a
    near-tie of the termination classifier: (N,) bool."""

    def on(step, s):
        tie = torch.zeros(s.shape[0], dtype=torch.bool)
        alive, x = torch.arange(s.shape[0]), s
        for _ in range(horizon):
            if alive.numel() == 0:
                break
            tie[alive] |= action_gap(net.q_values(x)) < TIE
            tr = step(x, net.greedy(x))
            if model.classifier is not None:
                tie[alive] |= model.classifier.logits(tr.s_tp1).abs() < LOGIT_TIE
            keep = ~tr.terminal_t
            alive, x = alive[keep], tr.s_tp1[keep]
        return tie

    e_count = model.ens.members
    if model.use.pessimism == "min_members":
        return torch.stack([on(model._step(e, 0.0), s_0) for e in range(e_count)]).any(0)
    if model.use.members_use == "random_rollout":
        state = model.generator.get_state()
        member = torch.randint(e_count, (s_0.shape[0],), generator=model.generator)
        model.generator.set_state(state)
        tie = torch.zeros(s_0.shape[0], dtype=torch.bool)
        for e in range(e_count):
            rows = member == e
            tie[rows] = on(model._step(e, model.penalty), s_0[rows])
        return tie
    if model.use.members_use == "random_step":  # the rollout's own draws, then as they were
        state = model.generator.get_state()
        tie = on(model.step, s_0)
        model.generator.set_state(state)
        return tie
    return on(model.step, s_0)


COMPILED_USES = list(USES)


@pytest.mark.parametrize("kind", ["known", "learned"])
@pytest.mark.parametrize("which", COMPILED_USES)
def test_every_compiled_use_equals_torch(silu_ensemble, learned_rt, small_data, kind, which):
    """Each member use and pessimism, with the env's reward and termination or learned ones:
    the compiled values equal torch's to float32 rounding on the rows without a near-tie, the
    same member draws (the generator ends where torch leaves it)."""
    ensemble = silu_ensemble
    net = balancing_net()
    s_0 = start_states(small_data)
    model = models(kind, ensemble, learned_rt, USES[which])
    assert backends.compiled_rollouts(net, model, "numba")
    tie = tie_rows(model, net, s_0, HORIZON)
    want = model.rollout_values(net.greedy, s_0, HORIZON, GAMMA)
    after_torch = model.generator.get_state()
    twin = models(kind, ensemble, learned_rt, USES[which])
    got = backends.rollout_values(twin, net, s_0, HORIZON, GAMMA, "numba")
    assert torch.equal(twin.generator.get_state(), after_torch)
    clear = ~tie
    diff = (got - want)[clear].abs()
    print(f"{kind} {which}: near-tie rows {int(tie.sum())}/{len(s_0)}, max |diff| "
          f"{float(diff.max()):.3g}, beyond 1e-4 (all rows) {int(((got - want).abs() > 1e-4).sum())}")  # fmt: skip
    assert int(tie.sum()) <= 0.05 * len(s_0), int(tie.sum())
    assert float(diff.max()) < 2e-5 * (1 + float(want.abs().max())), float(diff.max())
    assert float(want.std()) > 1.0  # values that vary: a real comparison


def test_learned_reward_is_clipped_to_the_data_range(learned_rt, small_data):
    """``dynamics.reward_clip``: every predicted reward lies in the data's range; unclipped,
    the same model predicts some beyond it, and the compiled values follow either way."""
    ens, classifier, (lo, hi) = learned_rt
    net = q_net("action_input", False)
    s = start_states(small_data)
    wide = s * 3  # states far from the data: the regression's reward wanders
    clipped = models("learned", None, learned_rt, MEAN)
    free = learned.LearnedModel(ens, MEAN, ENV, reward="learned", generator=torch.Generator(),
                                classifier=classifier)  # fmt: skip
    assert clipped.reward_max == hi and free.reward_max is None and free.reward_range is None
    a = net.greedy(wide)
    r_clip, r_free = clipped(wide, a).r_t, free(wide, a).r_t
    assert bool(((r_clip >= lo) & (r_clip <= hi)).all())
    assert bool(((r_free < lo) | (r_free > hi)).any())
    assert torch.equal(r_clip, r_free.clamp(lo, hi))
    for model in (clipped, free):
        one = backends.rollout_values(model, net, wide, 1, GAMMA, "numba")
        assert torch.allclose(one, model(wide, a).r_t, rtol=0, atol=1e-5)
    # the config: on by default for a learned reward, off on request, unused for a known one
    from conftest import typed_config

    fit, use = learned.settings(typed_config("dynamics=learned").dynamics)
    assert use.reward_clip is True
    off = learned.settings(typed_config("dynamics=learned", "dynamics.reward_clip=false").dynamics)
    assert off[1].reward_clip is False
    assert model_of(ens, reward="known").reward_range is None


@pytest.mark.parametrize("kind", ["known", "learned"])
def test_the_early_stop_leaves_the_running_max_as_it_is(
    silu_ensemble, learned_rt, small_data, kind
):
    """Max mode's floor on the learned path (the env's reward bound; the data's maximum of a
    clipped learned reward): a row comes back ``-inf`` only where its value is below its floor,
    the others as without a floor, so ``max(floor, v)`` is the same; some rows do stop."""
    net = balancing_net()
    s_0 = start_states(small_data)
    model = models(kind, silu_ensemble, learned_rt, MEAN)
    assert model.reward_max is not None
    v = backends.rollout_values(model, net, s_0, HORIZON, GAMMA, "numba")
    noise = torch.randn(len(v), generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    floor = v + noise
    floor[::7] = -math.inf  # logged rows: never stopped
    got = backends.rollout_values(model, net, s_0, HORIZON, GAMMA, "numba", floor)
    stopped = torch.isinf(got)
    assert 0.2 * len(v) < int(stopped.sum()) < 0.8 * len(v)
    assert not bool(stopped[::7].any())
    # rows that leave a block early change its others' products by rounding (BLAS), which a
    # near-tie turns into another trajectory: those rows aside
    clear = ~tie_rows(model, net, s_0, HORIZON)
    assert bool((v[stopped & clear] < floor[stopped & clear] + 1e-4).all())
    kept = ~stopped & clear
    print(f"{kind}: {int(stopped.sum())}/{len(v)} stopped, max |diff| of the others "
          f"{float((got[kept] - v[kept]).abs().max()):.3g}")  # fmt: skip
    assert torch.allclose(got[kept], v[kept], rtol=0, atol=1e-4)
    top_got, top_v = torch.maximum(floor, got)[clear], torch.maximum(floor, v)[clear]
    assert torch.allclose(top_got, top_v, rtol=0, atol=1e-4)
    # no bound, no early stop: an unclipped learned reward
    if kind == "learned":
        ens, classifier, _ = learned_rt
        free = learned.LearnedModel(ens, MEAN, ENV, reward="learned", generator=torch.Generator(),
                                    classifier=classifier)  # fmt: skip
        assert not bool(torch.isinf(backends.rollout_values(free, net, s_0, HORIZON, GAMMA,
                                                            "numba", floor)).any())  # fmt: skip


def test_learned_termination_episodes_equal_torch_over_a_short_horizon(learned_rt, small_data):
    """The classifier's episodes (model_survival with termination=learned): 20 steps row for
    row, away from the classifier's near-ties."""
    net = balancing_net()
    starts = start_states(small_data)
    model = models("learned", None, learned_rt, MEAN)
    assert backends.compiled_episodes(net, model, "numba")
    lengths, flags = backends.episodes(model, net, starts, 20, "numba")
    want_lengths, want_flags = torch_episodes(model, net, starts, 20)
    tie = tie_rows(model, net, starts, 20)
    assert int(tie.sum()) <= 0.05 * len(starts)
    assert torch.equal(lengths[~tie], want_lengths[~tie]) and torch.equal(
        flags[~tie], want_flags[~tie]
    )
    assert 0 < int(flags.sum()) < len(starts)


# -- episodes (the evaluator's definition on the ensemble mean; model_survival) ----------------
EPISODE_FIT = learned.EnsembleSettings(**{**FIT.__dict__, "max_epochs": 30})  # a better model


@pytest.fixture(scope="module")
def episode_model(small_data) -> learned.LearnedModel:
    """A SiLU ensemble on which the balancing network keeps the pole up from most starts."""
    return model_of(learned.fit_ensemble(small_data, EPISODE_FIT)[0])


EPISODE_NETS = {"balancing": balancing_net, "failing": lambda: q_net("action_input", False)}


def torch_episodes(model, net, starts, steps):
    from qmax.method.evaluate import episode_lengths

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
    """``model_survival`` through :func:`qmax.method.backends.survival`: the compiled episodes of the
    ensemble mean against ``backend=torch`` (the same definition, the data's episode starts)."""
    from qmax.compiled import kernels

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


def test_random_step_survival_is_the_means(ensemble, small_data):
    """A use without compiled rollouts: ``model_survival`` still steps the mean, compiled, and
    draws nothing from the model's stream."""
    net = q_net("action_input", False)
    model = model_of(ensemble, USES["random_step/none"])
    assert backends.compiled_episodes(net, model, "numba")
    starts = start_states(small_data, 50)
    state = model.generator.get_state()
    got = backends.survival(ENV, model, net, starts, 40, "numba")
    assert got == backends.survival(ENV, model, net, starts, 40, "torch")
    assert torch.equal(model.generator.get_state(), state)


def test_the_loop_logs_model_survival_on_the_compiled_path(small_data, monkeypatch):
    """A smoke ``dynamics=learned`` run (the default use): ``model_survival`` comes from the
    learned model's compiled episodes (its kernel called once an iteration, for ``eval.steps``
    steps; the equations' episode kernel is the simulator's evaluation's, not asked here)."""
    from conftest import typed_config
    from qmax import loop
    from qmax.compiled import learned as learned_kernels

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


def test_threads_share_out_blocks_with_the_same_numbers(learned_rt, small_data):
    """``threads`` > 1: the rows go in whole blocks to as many threads, each product on one
    BLAS thread, so the values, early stops and episodes equal one thread's bit for bit."""
    model = models("learned", None, learned_rt, MEAN)
    net = balancing_net()
    s_0 = torch.cat([start_states(small_data)] * 2)  # 1,600 rows: 4 blocks (a part of 64 rows)
    floor = backends.rollout_values(model, net, s_0, HORIZON, GAMMA, "numba") + 0.5
    before = torch.get_num_threads()
    runs = []
    try:
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            runs.append((
                backends.rollout_values(model, net, s_0, HORIZON, GAMMA, "numba"),
                backends.rollout_values(model, net, s_0, HORIZON, GAMMA, "numba", floor),
                backends.episodes(model, net, s_0, 200, "numba"),
            ))  # fmt: skip
    finally:
        torch.set_num_threads(before)
    one = runs[0]
    assert 0 < int(torch.isinf(one[1]).sum()) < len(s_0)
    for other in runs[1:]:
        assert torch.equal(other[0], one[0]) and torch.equal(other[1], one[1])
        assert torch.equal(other[2][0], one[2][0]) and torch.equal(other[2][1], one[2][1])
