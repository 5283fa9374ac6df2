"""qmax.data: random-policy collection on Gymnasium CartPole-v1 and the checked on-disk cache."""

import json
import logging

import pytest
import torch

from qmax import data
from qmax.envs import cartpole

SIZE = 500


@pytest.fixture(scope="module")
def collected() -> data.Transitions:
    return data.collect(cartpole.ENV, SIZE, 0)


def assert_same(a: data.Transitions, b: data.Transitions) -> None:
    for f in ("s_t", "a_t", "r_t", "s_tp1", "terminal_t"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f


def data_warnings(caplog) -> list[str]:
    return [
        r.getMessage()
        for r in caplog.records
        if r.name == "qmax.data.transitions" and r.levelno == logging.WARNING
    ]


def test_collect_shapes_and_dtypes(collected):
    d = collected
    assert len(d) == SIZE
    assert d.s_t.shape == (SIZE, 4) and d.s_t.dtype == torch.float64
    assert d.s_tp1.shape == (SIZE, 4) and d.s_tp1.dtype == torch.float64
    assert d.a_t.shape == (SIZE,) and d.a_t.dtype == torch.int64
    assert d.r_t.shape == (SIZE,) and d.r_t.dtype == torch.float64
    assert d.terminal_t.shape == (SIZE,) and d.terminal_t.dtype == torch.bool
    assert set(d.a_t.tolist()) == {0, 1}


def test_collect_chains_steps_and_resets_after_termination(collected):
    d = collected
    follows = torch.all(d.s_tp1[:-1] == d.s_t[1:], dim=1)
    # Random-policy episodes never reach the 500-step time limit, so only termination resets.
    assert torch.equal(follows, ~d.terminal_t[:-1])
    after_reset = d.s_t[1:][d.terminal_t[:-1]]
    assert len(after_reset) > 10
    assert bool((after_reset.abs() < 0.05).all())  # a fresh CartPole-v1 reset state
    assert bool((d.s_t[0].abs() < 0.05).all())


def test_collect_flags_rewards_and_states_agree_with_the_model(collected):
    d = collected
    assert torch.equal(d.terminal_t, cartpole.terminal(d.s_tp1))
    assert torch.equal(d.r_t, cartpole.reward(d.s_tp1))
    assert float((cartpole.step(d.s_t, d.a_t) - d.s_tp1).abs().max()) <= 1e-12


def test_collect_actions_roughly_balanced():
    a = data.collect(cartpole.ENV, 2000, 1).a_t.double()
    assert 0.45 < float(a.mean()) < 0.55


def test_collect_is_seeded(collected):
    assert_same(collected, data.collect(cartpole.ENV, SIZE, 0))
    other = data.collect(cartpole.ENV, SIZE, 1)
    assert not torch.equal(other.s_t, collected.s_t)
    assert not torch.equal(other.a_t, collected.a_t)


def test_cache_is_written_then_used(tmp_path, caplog, collected):
    caplog.set_level(logging.INFO, logger="qmax.data.transitions")
    first = data.load_or_collect(cartpole.ENV, tmp_path, SIZE, 0)
    npz, meta = data.cache_paths(tmp_path, cartpole.ENV, SIZE, 0)
    assert npz.exists() and meta.exists()
    assert "collecting" in caplog.text and "using cache" not in caplog.text
    assert data_warnings(caplog) == []
    assert_same(first, collected)

    caplog.clear()
    mtime = npz.stat().st_mtime_ns
    second = data.load_or_collect(cartpole.ENV, tmp_path, SIZE, 0)
    assert "using cache" in caplog.text and "collecting" not in caplog.text
    assert npz.stat().st_mtime_ns == mtime
    assert_same(second, collected)


def test_cache_for_another_request_is_a_different_file(tmp_path):
    data.load_or_collect(cartpole.ENV, tmp_path, SIZE, 0)
    assert (
        data.cache_paths(tmp_path, cartpole.ENV, SIZE, 1)[0]
        != data.cache_paths(tmp_path, cartpole.ENV, SIZE, 0)[0]
    )
    assert not data.load_or_collect(cartpole.ENV, tmp_path, SIZE, 1).s_t.equal(
        data.load_or_collect(cartpole.ENV, tmp_path, SIZE, 0).s_t
    )


def test_corrupt_npz_is_rebuilt_with_checksum_reason(tmp_path, caplog, collected):
    data.load_or_collect(cartpole.ENV, tmp_path, SIZE, 0)
    npz, _ = data.cache_paths(tmp_path, cartpole.ENV, SIZE, 0)
    raw = bytearray(npz.read_bytes())
    mid = len(raw) // 2
    raw[mid : mid + 16] = bytes(b ^ 0xFF for b in raw[mid : mid + 16])
    npz.write_bytes(bytes(raw))

    caplog.set_level(logging.INFO, logger="qmax.data.transitions")
    rebuilt = data.load_or_collect(cartpole.ENV, tmp_path, SIZE, 0)
    warnings = data_warnings(caplog)
    assert len(warnings) == 1 and "checksum" in warnings[0], warnings
    assert_same(rebuilt, collected)

    caplog.clear()
    assert_same(data.load_or_collect(cartpole.ENV, tmp_path, SIZE, 0), collected)
    assert "using cache" in caplog.text and data_warnings(caplog) == []


@pytest.mark.parametrize(
    ("key", "value"), [("size", 499), ("seed", 7), ("gymnasium_version", "0.0.1")]
)
def test_metadata_mismatch_is_rebuilt_naming_the_key(tmp_path, caplog, collected, key, value):
    data.load_or_collect(cartpole.ENV, tmp_path, SIZE, 0)
    _, meta_path = data.cache_paths(tmp_path, cartpole.ENV, SIZE, 0)
    meta = json.loads(meta_path.read_text())
    meta["metadata"][key] = value
    meta_path.write_text(json.dumps(meta))

    caplog.set_level(logging.INFO, logger="qmax.data.transitions")
    rebuilt = data.load_or_collect(cartpole.ENV, tmp_path, SIZE, 0)
    warnings = data_warnings(caplog)
    assert len(warnings) == 1 and f"'{key}'" in warnings[0], warnings
    others = {"size", "seed", "gymnasium_version"} - {key}
    assert not any(f"'{k}'" in warnings[0] for k in others)
    assert_same(rebuilt, collected)
    assert json.loads(meta_path.read_text())["metadata"] == data.cache_metadata(
        cartpole.ENV, SIZE, 0
    )


def test_unreadable_metadata_is_rebuilt(tmp_path, caplog, collected):
    data.load_or_collect(cartpole.ENV, tmp_path, SIZE, 0)
    _, meta_path = data.cache_paths(tmp_path, cartpole.ENV, SIZE, 0)
    meta_path.write_text('{"metadata": {"size": 5')

    caplog.set_level(logging.INFO, logger="qmax.data.transitions")
    rebuilt = data.load_or_collect(cartpole.ENV, tmp_path, SIZE, 0)
    warnings = data_warnings(caplog)
    assert len(warnings) == 1 and "unreadable" in warnings[0], warnings
    assert_same(rebuilt, collected)
    json.loads(meta_path.read_text())  # valid again


def test_missing_metadata_means_collect_again(tmp_path, caplog, collected):
    data.load_or_collect(cartpole.ENV, tmp_path, SIZE, 0)
    data.cache_paths(tmp_path, cartpole.ENV, SIZE, 0)[1].unlink()
    caplog.set_level(logging.INFO, logger="qmax.data.transitions")
    assert_same(data.load_or_collect(cartpole.ENV, tmp_path, SIZE, 0), collected)
    assert "collecting" in caplog.text and "using cache" not in caplog.text


def test_episode_starts_are_the_resets(collected):
    starts = data.episode_starts(collected)
    assert bool(starts[0])
    # a start follows a terminal transition or a time-limit reset; all are reset-distribution draws
    after_terminal = torch.zeros_like(starts)
    after_terminal[1:] = collected.terminal_t[:-1]
    assert bool(starts[after_terminal].all())
    assert bool((collected.s_t[starts].abs() <= 0.05).all())
    # every other row continues the previous one
    inner = ~starts
    inner[0] = False
    idx = inner.nonzero().squeeze(1)
    assert torch.equal(collected.s_t[idx], collected.s_tp1[idx - 1])
    assert int(starts.sum()) == int(collected.terminal_t[:-1].sum()) + 1  # no truncation here
