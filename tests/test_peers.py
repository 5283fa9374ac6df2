"""The peers, main-environment side (no d3rlpy needed): `src/peers.py export` writes exactly the
run's transitions; `src/peers.py score` scores a saved policy folder with our evaluator, whose
episode lengths are a plain Gymnasium loop's, logs one run per folder into a real MLflow store
that the analysis lists beside the qmax runs on the same data; a bad folder is a clear error.

The policies here are TorchScript files of the form d3rlpy's ``save_policy`` writes (a traced
function: float32 states (B, d) -> greedy actions (B,) int64), saved by the test; the d3rlpy side
itself is tested in tests_peers/ (`make peers-test`, in .venv-peers)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import gymnasium
import numpy as np
import pandas as pd
import pytest
import torch

from conftest import ROOT, compose_config
from qmax import analysis, data
from qmax.analysis.store import Peers
from qmax.data import user_data
from qmax.envs import cartpole
from qmax.experiment.config import as_plain, typed
from qmax.interop import peers
from small_runs import cli, small_run

peers_cli = cli("peers")
d3rlpy_side = cli("d3rlpy_peers")  # imports no d3rlpy at the top: its formats and counts
EPISODES, STEPS = 30, 300  # the scoring's evaluation here (the smoke bundle's is 20 x 200)

# two controllers: a = 1 where s . w > 0 (the first leans on the pole angle only)
WEIGHTS = {100: (0.0, 0.0, 1.0, 0.0), 200: (0.1, 0.5, 10.0, 2.0)}


def uri_of(folder: Path) -> str:
    return f"sqlite:///{folder / 'mlflow.db'}"


def traced_policy(w: tuple[float, ...], path: Path) -> Path:
    """A policy file as d3rlpy's ``save_policy`` writes one: ``torch.jit.trace`` of the greedy
    function on a dummy (1, d) batch, saved; ``argmax`` of the two actions' values, ties to 0."""
    weight = torch.tensor(w, dtype=torch.float32)

    def greedy(x: torch.Tensor) -> torch.Tensor:
        v = x @ weight
        return torch.argmax(torch.stack([torch.zeros_like(v), v], dim=1), dim=1)

    torch.jit.trace(greedy, torch.rand(1, len(w))).save(str(path))
    return path


def write_policy_folder(
    folder: Path, export_dir: Path, weights=WEIGHTS, mode="d3rlpy-test", **changes
) -> Path:
    """A policy folder as ``src/d3rlpy_peers.py train`` writes it: the policies and the
    manifest (``changes`` replace manifest entries)."""
    folder.mkdir(parents=True, exist_ok=True)
    identity = json.loads((export_dir / peers.DATASET_FILE).read_text())
    with np.load(export_dir / peers.TRANSITIONS_FILE) as f:
        counts = d3rlpy_side.conversion_counts({k: f[k] for k in f.files})
    checkpoints = []
    for step, w in weights.items():
        name = d3rlpy_side.POLICY_FILE.format(step)
        traced_policy(w, folder / name)
        checkpoints.append({"step": step, "file": name, "train_seconds": step / 100.0})
    manifest = {
        "format": d3rlpy_side.MANIFEST_FORMAT, "library": "d3rlpy", "d3rlpy_version": "2.8.1",
        "algorithm": "test", "algorithm_class": "Linear", "mode": mode, "seed": 0,
        "n_steps": max(weights), "checkpoint_every": 100, "threads": 1, "params": {},
        "config": {"batch_size": 32, "encoder_factory": {"type": "default", "params": {}}},
        "dataset": identity, "conversion": counts, "checkpoints": checkpoints, "finished": True,
        **changes,
    }  # fmt: skip
    (folder / peers.MANIFEST_FILE).write_text(json.dumps(manifest))
    return folder


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory) -> Path:
    """An export of the smoke config (collected cart-pole data) with the store and cache in a
    temporary folder."""
    tmp = tmp_path_factory.mktemp("peers")
    out = tmp / "export"
    argv = ["export", "experiment=smoke", f"dataset.cache_dir={tmp}/cache",
            f"tracking.uri={uri_of(tmp)}", "--out", str(out)]  # fmt: skip
    assert peers_cli.main(argv) == 0
    return out


def test_the_two_sides_read_the_same_formats():
    assert d3rlpy_side.EXPORT_FORMAT == peers.EXPORT_FORMAT
    assert d3rlpy_side.MANIFEST_FORMAT == peers.MANIFEST_FORMAT
    assert d3rlpy_side.ARRAYS == peers.ARRAYS and d3rlpy_side.MANIFEST == peers.MANIFEST_FILE
    assert set(d3rlpy_side.DEFAULT_ALGORITHMS) >= {
        "dqn", "double_dqn", "discrete_cql", "discrete_bcq", "discrete_bc",
    }  # fmt: skip


def test_export_writes_the_run_s_transitions(export_dir):
    """The npz is the collected dataset of the config (collected again here, bypassing the
    cache), with its episode starts; dataset.json names it as a run logs it."""
    want = data.collect(cartpole.ENV, 1000, 0)  # the smoke bundle: 1000 transitions, seed 0
    with np.load(export_dir / peers.TRANSITIONS_FILE) as f:
        got = {k: f[k] for k in f.files}
    assert sorted(got) == sorted(peers.ARRAYS)
    for k in ("s_t", "a_t", "r_t", "s_tp1", "terminal_t"):
        assert np.array_equal(got[k], getattr(want, k).numpy()), k
        assert got[k].dtype == getattr(want, k).numpy().dtype, k
    assert np.array_equal(got["episode_start"], data.episode_starts(want).numpy())
    ident = json.loads((export_dir / peers.DATASET_FILE).read_text())
    assert ident["transitions"] == 1000 and ident["episodes"] == int(got["episode_start"].sum())
    assert ident["transitions_sha256"] == peers.transitions_sha256(want)
    assert ident["params"]["dataset.size"] == "1000" and ident["params"]["env.name"] == "cartpole"
    assert "dataset.cache_dir" not in ident["params"]  # where it goes, not what it is
    assert ident["tags"] == {"env": "cartpole", "dataset": "random_policy"}


def test_export_of_a_user_file_keeps_its_episode_flags(tmp_path):
    """Any dataset source: a user's .npz (dataset=file) with its own episode_start flags is
    exported as the runner reads it, flags included, with the digest a run tags it with."""
    tr = data.collect(cartpole.ENV, 300, 3)
    flags = data.episode_starts(tr).clone()
    flags[150] = True  # the user says an episode starts here, though the states continue
    src = tmp_path / "mine.npz"
    np.savez(src, **{k: getattr(tr, k).numpy() for k in peers.ARRAYS[:5]}, episode_start=flags)
    out = tmp_path / "export"
    argv = ["export", "dataset=file", f"dataset.path={src}", "experiment=smoke", "--out", str(out)]
    assert peers_cli.main(argv) == 0
    with np.load(out / peers.TRANSITIONS_FILE) as f:
        assert np.array_equal(f["episode_start"], flags.numpy())
        assert np.array_equal(f["s_tp1"], tr.s_tp1.numpy())
    ident = json.loads((out / peers.DATASET_FILE).read_text())
    c = typed(compose_config("dataset=file", f"dataset.path={src}", "experiment=smoke"))
    user = user_data.load_file(src, n_actions=2, min_rows=100, limit=c.dataset.size)
    assert ident["tags"]["dataset_sha256"] == user_data.digest(user)
    assert ident["params"]["dataset.path"] == str(src)


def gymnasium_lengths(policy, starts: torch.Tensor, steps: int) -> tuple[list[int], list[bool]]:
    """Episode lengths (capped at ``steps``) and success of ``policy`` in a plain Gymnasium
    CartPole-v1 loop from ``starts``: the time limit at ``steps``, actions from the policy on
    Gymnasium's float32 observations."""
    env = gymnasium.make("CartPole-v1", max_episode_steps=steps)
    lengths, ok = [], []
    for s0 in starts.numpy():
        env.reset(seed=0)
        env.unwrapped.state = s0.copy()  # the evaluator's start state
        obs, n = s0.astype(np.float32), 0
        while True:
            a = int(policy(torch.from_numpy(obs[None]))[0])
            obs, _, terminated, truncated, _ = env.step(a)
            n += 1
            if terminated or truncated:
                break
        lengths.append(n)
        ok.append(not terminated)
    env.close()
    return lengths, ok


def test_scoring_is_a_plain_gymnasium_loop(export_dir, tmp_path):
    folder = write_policy_folder(tmp_path / "policies" / "test_seed0", export_dir)
    argv = ["score", str(folder), f"eval.episodes={EPISODES}", f"eval.steps={STEPS}"]
    assert peers_cli.main(argv) == 0
    c = typed(compose_config("experiment=smoke", f"eval.episodes={EPISODES}"))
    starts = cartpole.ENV.reset_states(EPISODES, torch.Generator().manual_seed(c.eval.seed))
    client = analysis.open_store(uri_of(export_dir.parent))
    exp = client.get_experiment_by_name("qmax-cartpole")
    (run,) = client.search_runs([exp.experiment_id], "tags.mode = 'd3rlpy-test'")
    seen = set()
    for step in WEIGHTS:
        module = torch.jit.load(str(folder / d3rlpy_side.POLICY_FILE.format(step)))
        lengths, ok = gymnasium_lengths(module, starts, STEPS)
        ours = peers.score_policy(module, cartpole.ENV, typed(compose_config(
            "experiment=smoke", f"eval.episodes={EPISODES}", f"eval.steps={STEPS}")))  # fmt: skip
        assert ours.lengths.tolist() == lengths
        history = {
            name: {m.step: m.value for m in client.get_metric_history(run.info.run_id, name)}
            for name in ("success_rate", "mean_episode_length", "time_train_s")
        }
        assert history["mean_episode_length"][step] == pytest.approx(np.mean(lengths), abs=1e-12)
        assert history["success_rate"][step] == pytest.approx(np.mean(ok), abs=1e-12)
        assert history["time_train_s"][step] == step / 100.0
        seen.add((min(lengths), max(lengths)))
    assert len(seen) == 2 and max(hi for _, hi in seen) == STEPS  # varied, and one succeeds
    assert run.data.tags["qmax.peer"] == "d3rlpy" and run.data.params["eval.steps"] == str(STEPS)
    # a second score of the same folder and evaluation finds the run and skips
    assert peers_cli.main(argv) == 0
    assert len(client.search_runs([exp.experiment_id], "tags.mode = 'd3rlpy-test'")) == 1


def test_the_analysis_lists_the_peers_beside_the_runs(export_dir, tmp_path):
    """A qmax run and a peer on the same data and evaluation: one table; a peer on the same data
    with another evaluation is counted, not listed; the newest sweep is still the qmax run's."""
    tmp = export_dir.parent
    uri = uri_of(tmp)
    run_id = small_run(uri, tmp)  # the export's config: smoke, its cache, its store
    write_policy_folder(tmp_path / "a", export_dir, mode="d3rlpy-same")
    write_policy_folder(tmp_path / "b", export_dir, mode="d3rlpy-other-eval")
    assert peers_cli.main(["score", str(tmp_path / "a")]) == 0  # the smoke evaluation
    assert peers_cli.main(["score", str(tmp_path / "b"), "eval.episodes=7"]) == 0
    client = analysis.open_store(uri)
    qrun = client.get_run(run_id)
    peer = client.search_runs(
        [qrun.info.experiment_id], "tags.mode = 'd3rlpy-same'"
    )[0]  # fmt: skip
    for k, v in peer.data.params.items():
        if k.startswith(("dataset.", "env.", "eval.")):
            assert qrun.data.params[k] == v, k  # the same names and values as the run's
    assert peer.data.tags["dataset"] == qrun.data.tags["dataset"]
    sel = analysis.select_runs(client, uri, "qmax-cartpole")  # the newest sweep: not a peer's
    assert [r.info.run_id for r in sel.runs] == [run_id]
    report = analysis.write_report(client, sel, tmp_path / "report")
    assert set(report.peers["mode"]) == {"d3rlpy-same"} and report.peers_elsewhere >= 1
    comp = report.comparison
    assert list(comp["mode"]) == ["max"] * 3 + ["d3rlpy-same"] * 2
    assert list(comp["reported"][3:]) == [analysis.PEER_FINAL, analysis.PEER_BEST]
    final = report.peers.iloc[0]
    assert final["final_step"] == 200 and final["train_seconds"] == 2.0
    text = (tmp_path / "report" / "summary.md").read_text()
    assert (
        "Reliability beside the peers" in text
        and "best checkpoint in hindsight (upper bound)" in text
    )
    assert (tmp_path / "report" / "comparison.csv").is_file()
    bare = analysis.write_report(client, sel, tmp_path / "bare", peers=False)
    assert (
        bare.comparison is None
        and "Reliability beside the peers" not in (tmp_path / "bare" / "summary.md").read_text()
    )
    assert peers.dataset_params(as_plain(compose_config("experiment=smoke"))) == {
        k: v for k, v in qrun.data.params.items() if k.startswith(("dataset.", "env."))
        and k != "dataset.cache_dir"
    }  # fmt: skip


def _corrupt(folder: Path, export_dir: Path, case: str) -> list[str]:
    """Break a policy folder as ``case`` says; returns extra score overrides."""
    manifest_path = folder / peers.MANIFEST_FILE
    manifest = json.loads(manifest_path.read_text())
    first = folder / manifest["checkpoints"][0]["file"]
    if case == "no manifest":
        manifest_path.unlink()
    elif case == "not json":
        manifest_path.write_text("{not json")
    elif case == "missing keys":
        manifest_path.write_text(json.dumps({"format": 1}))
    elif case == "unfinished":
        manifest_path.write_text(json.dumps({**manifest, "finished": False}))
    elif case == "missing policy":
        first.unlink()
    elif case == "not torchscript":
        first.write_bytes(b"not a zip file")
    elif case == "values, not actions":

        def values(x: torch.Tensor) -> torch.Tensor:
            return torch.stack([x[:, 0], x[:, 2]], dim=1)

        torch.jit.trace(values, torch.rand(1, 4)).save(str(first))
    elif case == "other data":
        return ["dataset.seed=1"]
    elif case == "other transitions":
        ident = {**manifest["dataset"], "transitions_sha256": "0" * 64}
        manifest_path.write_text(json.dumps({**manifest, "dataset": ident}))
    return []


BAD = {
    "no manifest": "neither a manifest.json nor policies",
    "not json": "not JSON",
    "missing keys": "manifest.json: no library, algorithm",
    "unfinished": "the training did not finish",
    "missing policy": "no such policy file",
    "not torchscript": "not a TorchScript policy",
    "values, not actions": "not 3 actions",
    "other data": "dataset.seed: '0' -> '1'",
    "other transitions": "not those the peer was trained on",
}


def test_an_export_s_unfinished_training_is_skipped_and_the_others_scored(
    export_dir, tmp_path, capsys
):
    """Scoring an export while one of its trainings still runs: the finished folder is scored,
    the unfinished one is named and skipped; named by itself it stays an error."""
    export = tmp_path / "export"
    shutil.copytree(export_dir, export, ignore=shutil.ignore_patterns("policies"))
    write_policy_folder(export / "policies" / "a_seed0", export, mode="d3rlpy-done")
    write_policy_folder(export / "policies" / "b_seed0", export, mode="d3rlpy-running",
                        finished=False)  # fmt: skip
    assert peers_cli.main(["score", str(export)]) == 0
    out = capsys.readouterr().out
    assert "skipped: " in out and "b_seed0" in out and "the training did not finish" in out
    client = analysis.open_store(uri_of(export_dir.parent))
    exp = client.get_experiment_by_name("qmax-cartpole")
    assert client.search_runs([exp.experiment_id], "tags.mode = 'd3rlpy-done'")
    assert not client.search_runs([exp.experiment_id], "tags.mode = 'd3rlpy-running'")
    assert peers_cli.main(["score", str(export / "policies" / "b_seed0")]) == 2


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_policy_folder_is_a_clear_error(export_dir, tmp_path, capsys, case):
    folder = write_policy_folder(tmp_path / "p", export_dir, mode=f"d3rlpy-bad-{case}")
    extra = _corrupt(folder, export_dir, case)
    assert peers_cli.main(["score", str(folder), *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("peers: error: ") and BAD[case] in err, err
    client = analysis.open_store(uri_of(export_dir.parent))
    exp = client.get_experiment_by_name("qmax-cartpole")
    if exp is not None:  # nothing was logged
        assert not client.search_runs([exp.experiment_id], f"tags.mode = 'd3rlpy-bad-{case}'")


def test_train_without_the_peers_environment_says_how_to_make_it(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(peers_cli, "PEERS_PYTHON", tmp_path / "absent" / "python")
    assert peers_cli.main(["train", str(tmp_path), "--algorithm", "dqn"]) == 2
    assert "make peers" in capsys.readouterr().err


def test_the_main_suite_does_not_collect_the_peers_tests():
    """tests_peers/ needs d3rlpy: only `make peers-test` (in .venv-peers) runs it."""
    import tomllib

    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    assert cfg["testpaths"] == ["tests"]
    assert (ROOT / "tests_peers").is_dir()


@pytest.mark.slow
def test_judge_logs_qmaxs_offline_metric_into_the_scored_runs(export_dir, tmp_path):
    """`src/peers.py judge`: policy_value and model_survival of every checkpoint on the learned
    model of the data, the numbers of qmax.interop.judge on that model, logged into the scored
    run at the checkpoints' steps; judged again: skipped; the analysis picks by them."""
    from mlflow.tracking import MlflowClient

    from qmax.interop.judge import judge
    from qmax.models import builders

    folder = write_policy_folder(
        export_dir / "policies" / "judged_seed0", export_dir, mode="d3rlpy-judged"
    )
    uri = uri_of(tmp_path)
    where = [f"tracking.uri={uri}", f"dataset.cache_dir={tmp_path}/cache"]
    evaluation = [f"eval.episodes={EPISODES}", f"eval.steps={STEPS}"]
    assert peers_cli.main(["score", str(folder), *where, *evaluation]) == 0
    model_args = ["dynamics=learned", "dynamics.max_epochs=30", "rollout.horizon=50"]
    assert peers_cli.main(["judge", str(folder), *where, *evaluation]) == 2  # needs the model
    # a scoring by another code version is found too (its key under its own version)
    pf = peers.read_policy_folder(folder)
    plain = as_plain(compose_config(*pf.identity["overrides"], *where, *evaluation))
    scorer = MlflowClient(uri)
    exp_id = scorer.get_experiment_by_name("qmax-cartpole").experiment_id
    scored = peers.scored_run(scorer, exp_id, pf, plain)
    scorer.set_tag(scored.info.run_id, "code_version", "0ld")
    scorer.set_tag(scored.info.run_id, "run_key", peers.run_key(pf, plain, "0ld"))
    assert peers_cli.main(["judge", str(folder), *where, *evaluation, *model_args]) == 0
    client = MlflowClient(uri)
    (run,) = [
        r
        for r in client.search_runs([client.get_experiment_by_name("qmax-cartpole").experiment_id])
        if r.data.tags.get("mode") == "d3rlpy-judged"
    ]
    values = {m.step: m.value for m in client.get_metric_history(run.info.run_id, "policy_value")}
    survival = {
        m.step: m.value for m in client.get_metric_history(run.info.run_id, "model_survival")
    }
    assert sorted(values) == sorted(survival) == sorted(WEIGHTS)
    assert json.loads(run.data.tags[peers.JUDGE_TAG])["horizon"] == 50

    # the same numbers from the judge on the same model, policy by policy
    c = typed(compose_config("experiment=smoke", *where, *evaluation, *model_args))
    d = data.collect(cartpole.ENV, 1000, 0)
    model = builders.build(c.dynamics, cartpole.ENV, d, c.dataset.cache_dir, c.seed)
    for step in WEIGHTS:
        module = peers.load_policy(folder / d3rlpy_side.POLICY_FILE.format(step), 4, 2)
        j = judge(peers.as_policy(module), model, d, cartpole.ENV, 50, c.rollout.gamma, STEPS)
        assert values[step] == pytest.approx(j.policy_value, rel=1e-12, abs=1e-12)
        assert survival[step] == pytest.approx(j.model_survival, abs=1e-12)
    assert values[200] != values[100]  # two policies, two values: the test can tell them apart

    before = len(client.get_metric_history(run.info.run_id, "policy_value"))
    assert peers_cli.main(["judge", str(folder), *where, *evaluation, *model_args]) == 0
    assert len(client.get_metric_history(run.info.run_id, "policy_value")) == before  # skipped


def test_the_judge_picks_a_peers_checkpoint_as_qmax_picks_its_iterations():
    """peer_selection: the checkpoint of highest policy_value (ties to the earliest), its
    success, and each offline score's rank correlation with the success over the checkpoints;
    the comparison reports the picked checkpoint only where every run was judged."""
    rows = []
    for run, values in (("a", [1.0, 3.0, 3.0, 2.0]), ("b", [None] * 4)):
        for k, (step, success) in enumerate(
            zip((10, 20, 30, 40), (0.1, 0.9, 0.5, 0.2), strict=True)
        ):
            rows.append({
                "run_id": run, "run_name": run, "mode": "d3rlpy-x", "seed": "0",
                "algorithm": "X", "n_steps": "40", "step": step, "success_rate": success,
                "mean_episode_length": 100.0 + k, "time_train_s": 1.0,
                "policy_value": values[k], "model_survival": None if values[k] is None else success,
            })  # fmt: skip
    sel = analysis.peer_selection(pd.DataFrame(rows)).set_index("run_id")
    assert sel.loc["a", "picked_step"] == 20 and sel.loc["a", "picked_success"] == 0.9
    assert sel.loc["a", "final_step"] == 40 and sel.loc["a", "best_step"] == 20
    # ranks of policy_value (1, 3.5, 3.5, 2) against those of success (1, 4, 3, 2)
    want = pd.Series([1, 3.5, 3.5, 2]).corr(pd.Series([1, 4, 3, 2]))
    assert sel.loc["a", "rank_r_policy_value"] == pytest.approx(want)
    assert sel.loc["a", "rank_r_model_survival"] == pytest.approx(1.0)
    assert np.isnan(sel.loc["b", "picked_success"]) and np.isnan(
        sel.loc["b", "rank_r_policy_value"]
    )
    # d3rlpy's FQE estimates pick the same way: run a's estimates rank the checkpoints 3 > 1 > 4 > 2
    frame = pd.DataFrame(rows)
    frame["fqe_estimate"] = [0.2, 0.1, 0.9, 0.15, None, None, None, None]
    fqe = analysis.peer_selection(frame).set_index("run_id")
    assert fqe.loc["a", "fqe_picked_step"] == 30 and fqe.loc["a", "fqe_picked_success"] == 0.5
    want_fqe = pd.Series([3, 1, 4, 2]).corr(pd.Series([1, 4, 3, 2]))
    assert fqe.loc["a", "rank_r_fqe"] == pytest.approx(want_fqe)
    assert np.isnan(fqe.loc["b", "fqe_picked_success"])
    table = pd.DataFrame({"run_id": [], "iteration": [], "mean_episode_length": []})
    cols = ["mode", "selected_by", "iterations", "run_id"]
    cols += [f"{w}_{k}" for w in ("selected", "final", "best") for k in ("iteration", "success")]
    empty = pd.DataFrame(columns=cols)  # no qmax series: the peers' rows alone
    judged = analysis.comparison(table, empty, sel.reset_index().iloc[:1])
    assert analysis.PEER_PICKED in set(judged["reported"])
    both = analysis.comparison(table, empty, sel.reset_index())
    assert analysis.PEER_PICKED not in set(both["reported"])  # run b was not judged
    estimated = analysis.comparison(table, empty, fqe.reset_index().iloc[:1])
    row = estimated.set_index("reported").loc[analysis.PEER_FQE_PICKED]
    assert row["success_mean"] == 0.5 and row["works"] == 0
    assert analysis.PEER_FQE_PICKED not in set(both["reported"])


def test_fqe_estimates_are_logged_into_the_scored_run(export_dir, tmp_path, monkeypatch, capsys):
    """`src/peers.py fqe`'s main-environment half: the estimates of a folder's ``fqe.json`` (as
    src/d3rlpy_peers.py fqe writes it) logged into its scored run as fqe_estimate at the
    checkpoints' steps with the tag fqe; logged again: skipped; an estimate file that misses a
    checkpoint, or an unscored folder, is a clear error before any work."""
    from mlflow.tracking import MlflowClient

    folder = write_policy_folder(
        export_dir / "policies" / "fqe_seed0", export_dir, mode="d3rlpy-fqe"
    )
    uri = uri_of(tmp_path)
    where = [f"tracking.uri={uri}", f"dataset.cache_dir={tmp_path}/cache"]
    evaluation = [f"eval.episodes={EPISODES}", f"eval.steps={STEPS}"]
    monkeypatch.setattr(peers_cli, "PEERS_PYTHON", tmp_path / "no-venv" / "python")
    assert peers_cli.main(["fqe", str(folder), *where, *evaluation]) == 2
    assert "not scored in experiment" in capsys.readouterr().err  # before d3rlpy is asked
    assert peers_cli.main(["score", str(folder), *where, *evaluation]) == 0
    assert peers_cli.main(["fqe", str(folder), *where, *evaluation]) == 2
    assert "make peers" in capsys.readouterr().err  # the peers' environment is missing
    pf = peers.read_policy_folder(folder)
    c = typed(compose_config(*pf.identity["overrides"], *where, *evaluation))
    plain = as_plain(compose_config(*pf.identity["overrides"], *where, *evaluation))
    with pytest.raises(peers.PeerError, match="no fqe.json"):
        peers.log_fqe(pf, c, plain)
    settings = {"format": 1, "n_steps": 10000, "seed": 0, "config": {"gamma": 0.99}}
    estimates = {100: 3.5, 200: 7.25}
    fqe_file = folder / peers.FQE_FILE
    fqe_file.write_text(json.dumps({"settings": settings, "checkpoints": [
        {"step": 100, "file": "x", "estimate": 3.5, "seconds": 1.0}]}))  # fmt: skip
    with pytest.raises(peers.PeerError, match=r"estimates for steps \[100\]"):
        peers.log_fqe(pf, c, plain)
    fqe_file.write_text(
        json.dumps(
            {
                "settings": settings,
                "checkpoints": [
                    {"step": k, "file": "x", "estimate": v, "seconds": 1.0}
                    for k, v in estimates.items()
                ],
            }
        )
    )
    run_id = peers.log_fqe(pf, c, plain, say=lambda s: None)
    client = MlflowClient(uri)
    got = {m.step: m.value for m in client.get_metric_history(run_id, peers.FQE_METRIC)}
    assert got == estimates
    assert json.loads(client.get_run(run_id).data.tags[peers.FQE_TAG]) == settings
    said = []
    peers.log_fqe(pf, c, plain, say=said.append)
    assert "already logged" in said[0]
    assert len(client.get_metric_history(run_id, peers.FQE_METRIC)) == 2  # skipped
    table = analysis.peer_table(client, Peers((client.get_run(run_id),), 0))
    assert table.set_index("step")["fqe_estimate"].to_dict() == estimates


def traced_swing_up(path: Path, scale: float = 1.0) -> Path:
    """A continuous algorithm's policy file (as d3rlpy's ``save_policy`` writes one): the
    pendulum's swing-up controller (energy shaping, then the LQR) on the internal state
    ``(th, thdot)``, box torques (B, 1) float32; ``scale`` multiplies its torque (0: none)."""
    k = torch.tensor([19.69321655, 5.26250008])

    def act(x: torch.Tensor) -> torch.Tensor:
        th, thdot = x[:, 0], x[:, 1]
        energy = 0.5 * thdot * thdot + 15.0 * (torch.cos(th) - 1.0)
        pump = -energy * torch.where(thdot >= 0, 1.0, -1.0)
        lqr = -(k[0] * th + k[1] * thdot)
        u = torch.where(th.abs() < 0.4, lqr, pump).clamp(-2.0, 2.0) * scale
        return u.unsqueeze(1)

    torch.jit.trace(act, torch.rand(1, 2)).save(str(path))
    return path


def test_a_continuous_peer_is_scored_on_the_box(tmp_path):
    """A continuous action's export carries its candidates; a continuous algorithm's policy
    (box torques) is checked for the box, stepped by the equations at its own torque (the
    view's angle wrapping kept) and scored by the pendulum's upright success, and logged; the
    judge refuses it (the learned model takes the candidates' index)."""
    from qmax.envs import GRIDDED

    out = tmp_path / "export"
    argv = ["export", "experiment=smoke", "env=pendulum", "dataset=expert", "dataset.size=400",
            f"dataset.cache_dir={tmp_path}/cache", f"tracking.uri={uri_of(tmp_path)}",
            "--out", str(out)]  # fmt: skip
    assert peers_cli.main(argv) == 0
    identity = json.loads((out / peers.DATASET_FILE).read_text())
    env = GRIDDED["pendulum"]
    assert identity["env"]["action_values"] == list(env.action_values)
    assert peers.box_bounds(identity) == (-2.0, 2.0)
    # the box model at a candidate's torque is the grid view's step
    s = env.reset_states(64, torch.Generator().manual_seed(0))
    a = torch.arange(64) % 21
    u = torch.tensor(env.action_values, dtype=torch.float64)[a]
    assert torch.equal(peers.box_model(env)(s, u).s_tp1, env.step(s, a))

    folder = tmp_path / "policies" / "swing_seed0"
    folder.mkdir(parents=True)
    traced_swing_up(folder / d3rlpy_side.POLICY_FILE.format(10))
    traced_swing_up(folder / d3rlpy_side.POLICY_FILE.format(20), scale=0.0)
    with np.load(out / peers.TRANSITIONS_FILE) as f:
        counts = d3rlpy_side.conversion_counts({k: f[k] for k in f.files})
    manifest = {
        "format": d3rlpy_side.MANIFEST_FORMAT, "library": "d3rlpy", "d3rlpy_version": "2.8.1",
        "algorithm": "swing", "algorithm_class": "Controller", "mode": "d3rlpy-swing", "seed": 0,
        "n_steps": 20, "checkpoint_every": 10, "threads": 1, "params": {}, "config": {},
        "dataset": identity, "conversion": counts, "finished": True,
        "checkpoints": [{"step": 10, "file": d3rlpy_side.POLICY_FILE.format(10),
                         "train_seconds": 1.0},
                        {"step": 20, "file": d3rlpy_side.POLICY_FILE.format(20),
                         "train_seconds": 2.0}],
    }  # fmt: skip
    (folder / peers.MANIFEST_FILE).write_text(json.dumps(manifest))
    assert peers_cli.main(["score", str(folder), "eval.episodes=50"]) == 0
    client = analysis.open_store(uri_of(tmp_path))
    exp = client.get_experiment_by_name("qmax-pendulum")
    (run,) = client.search_runs([exp.experiment_id], "tags.mode = 'd3rlpy-swing'")
    success = {m.step: m.value for m in client.get_metric_history(run.info.run_id, "success_rate")}
    assert success[10] >= 0.98 and success[20] == 0.0  # the controller; no torque at all
    # a policy that leaves the box is refused before any scoring
    bad = tmp_path / "bad.pt"
    torch.jit.trace(lambda x: x[:, :1] * 0 + 3.0, torch.rand(1, 2)).save(str(bad))
    with pytest.raises(peers.PeerError, match=r"not box actions in \[-2.0, 2.0\]"):
        peers.load_policy(bad, 2, 21, (-2.0, 2.0))
    with pytest.raises(peers.PeerError, match="not integers"):
        peers.load_policy(folder / d3rlpy_side.POLICY_FILE.format(10), 2, 21)
    judge_argv = ["judge", str(folder), "dynamics=learned", "eval.episodes=50"]
    assert peers_cli.main(judge_argv) != 0
