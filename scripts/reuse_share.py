"""How much of an iteration's rollouts the previous iteration already walked: the share of
state-steps that trajectory reuse could skip, measured on a real run.

A deterministic model (the equations, a learned ensemble's mean) sends policy ``pi_i`` from a
start ``s_0`` along the same states as ``pi_{i-1}`` until the first state where their actions
differ. So the model steps before that state need not be taken again, only the new policy's
actions along the old path. This script runs the loop of a config in-process (no tracking), keeps
every iteration's acting policy and the start states of its rollouts (the data's next states or
every action's, Figure 1's probe, the episode starts of ``model_survival``), and afterwards, on a
sample of each set, walks ``pi_{i-1}``'s paths on the model's point prediction (torch) and finds
each row's first changed action under ``pi_i``:

    reusable share_i = sum_rows k*_row / sum_rows L_row(pi_i)

with ``k*`` the steps before the first change (the whole old path if none) and ``L`` the new
policy's own path length. Max mode's early stop of rows below the running max is left out (every
path runs to its end), so the share is of the full paths. Also counted: iterations whose policy
is the previous one's to the bit (all their rollouts are the previous ones').

    python scripts/reuse_share.py --sample 2000 -- dynamics=learned mode=max \
        targets.actions=all policy.distill=true eval.select_gamma=1.0 iterations=20
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from benchmarks.common import compose_typed  # noqa: E402
from qmax.data import sources  # noqa: E402
from qmax.loop import Settings, run_loop  # noqa: E402
from qmax.loop import loop as loop_module  # noqa: E402
from qmax.models import builders  # noqa: E402


def paths(model, net, s_0: torch.Tensor, steps: int):
    """``net``'s greedy paths from ``s_0`` (N, d) on ``model`` (one step ``(s, a) ->
    Transition``): the states where each row acts, (N, steps, d) (NaN past its end), its actions
    (N, steps) (-1 past the end) and each row's length (steps until terminal, or ``steps``)."""
    n, d = s_0.shape
    states = torch.full((n, steps, d), float("nan"), dtype=torch.float64)
    actions = torch.full((n, steps), -1, dtype=torch.int64)
    length = torch.full((n,), steps, dtype=torch.int64)
    alive = torch.arange(n)
    s = s_0
    for k in range(steps):
        if alive.numel() == 0:
            break
        a = net.greedy(s)
        states[alive, k], actions[alive, k] = s, a
        tr = model(s, a)
        ended = tr.terminal_t
        length[alive[ended]] = k + 1
        alive, s = alive[~ended], tr.s_tp1[~ended]
    return states, actions, length


def first_change(net, states: torch.Tensor, actions: torch.Tensor, length: torch.Tensor):
    """Per row, the steps of the old path before ``net`` acts differently (its length if never)."""
    n, steps, d = states.shape
    walked = actions >= 0
    new = torch.full_like(actions, -1)
    new[walked] = net.greedy(states[walked])
    differs = (new != actions) & walked
    k = torch.where(differs.any(1), differs.int().argmax(1), length)
    return k


def same_params(a, b) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sample", type=int, default=2000, help="rows per set (survival: / 10)")
    ap.add_argument("--out", type=Path, default=None, help="write the table as JSON here")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    c = compose_typed(args.overrides)
    torch.set_num_threads(c.threads)
    prep = sources.prepare(sources.Request.of(c))
    data = prep.load()
    model = builders.build(c.dynamics, prep.env, data, c.dataset.cache_dir, c.seed)
    s = Settings.of(c)

    seen: list[dict] = []  # per iteration: the policy and the start states of each set
    original_policy = loop_module.Learner.policy

    def record_policy(self):  # the loop asks for pi_i once, at the start of iteration i
        net = original_policy(self)
        seen.append({"net": copy.deepcopy(net), "policy": net})
        return net

    original_values = loop_module.backends.next_state_values

    def record_values(m, net, tr, horizon, gamma, backend, floor=None):
        it = seen[-1]
        if net is it["policy"] and m is model and "probe" not in it:  # data first, then probe
            it["probe" if "data" in it else "data"] = tr.s_tp1[~tr.terminal_t]
        return original_values(m, net, tr, horizon, gamma, backend, floor)

    original_survival = loop_module.backends.survival

    def record_survival(env, m, net, starts, steps, backend):
        seen[-1]["survival"] = starts
        return original_survival(env, m, net, starts, steps, backend)

    loop_module.Learner.policy = record_policy
    loop_module.backends.next_state_values = record_values
    loop_module.backends.survival = record_survival
    t0 = time.time()
    run_loop(data, s, env=prep.env, model=model)
    print(f"run: {len(seen)} iterations in {time.time() - t0:.0f} s", flush=True)

    point = model.mean
    g = torch.Generator().manual_seed(0)
    sets = {"data": s.horizon, "probe": s.horizon, "survival": s.eval.steps}
    picks = {}
    for name in sets:
        if name in seen[0]:
            n = seen[0][name].shape[0]
            k = min(n, args.sample if name != "survival" else max(1, args.sample // 10))
            picks[name] = torch.randperm(n, generator=g)[:k]
    rows = []
    old = {}
    for i, it in enumerate(seen):
        row = {"iteration": i}
        if i > 0:
            row["identical_policy"] = same_params(it["net"], seen[i - 1]["net"])
        for name, steps in sets.items():
            if name not in it:
                continue
            starts = it[name][picks[name]]
            st, ac, ln = paths(point, it["net"], starts, steps)
            if name in old and old[name][0].shape[0] == starts.shape[0]:
                prev_starts, prev_st, prev_ac, prev_ln = old[name]
                # the same start states (the data's rows; a learned model's all-action rows move
                # with the policy's rows only if the model does, which it does not)
                same_start = (prev_starts == starts).all(1)
                k = first_change(it["net"], prev_st, prev_ac, prev_ln)
                k = torch.where(same_start, k, torch.zeros_like(k))
                row[name] = float(k.sum()) / float(ln.sum())
            old[name] = (starts, st, ac, ln)
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.out is not None:
        args.out.write_text(json.dumps({"overrides": args.overrides, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
