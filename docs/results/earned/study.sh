#!/usr/bin/env bash
# The earned-targets study, the commands as they ran: one job at a time (hydra/launcher=basic), niced,
# into experiment qmax-earned. Run from a checkout of the study's commit; STORE (default: this
# checkout) is where mlflow.db, multirun/ and data/ live, so a frozen copy of the code can run
# while the worktree is edited (the study ran from `git archive` copies of e0c9116 (screen) and
# 1d8253a (policy) with STORE=the worktree).
#   bash docs/results/earned/study.sh screen   # the three target rules, data targets, seeds 0-4
#   bash docs/results/earned/study.sh policy   # the distilled policy, seeds 0-9
#   bash docs/results/earned/study.sh compare  # baseline + distill; distill + average=5 + per-action head
#   bash docs/results/earned/study.sh screen50 # decayed (the best rule), 50 iterations, seeds 0-9
#   bash docs/results/earned/study.sh final    # the distilled policy, 100 iterations, seeds 0-9
#   bash docs/results/earned/study.sh report   # the two analysis reports and the table
# Every run logs policy_value_select (horizon 5,000, the success criterion's; the screen at
# rollout.gamma 0.99, the policy sweeps undiscounted, eval.select_gamma=1) and model_survival,
# so the analysis can select by all three metrics. 30 iterations, not the 50 / 100: what
# the session's time allowed.
set -euo pipefail
PY=${PY:-python}
STORE=${STORE:-$PWD}
COMMON="iterations=30 tracking.experiment=qmax-earned eval.select_horizon=5000 eval.survival=true
hydra/launcher=basic tracking.uri=sqlite:///$STORE/mlflow.db dataset.cache_dir=$STORE/data/cache"
sweep() {  # sweep folder name, seeds, overrides...
  local name=$1 seeds=$2; shift 2
  local t0=$(date +%s)
  nice -n 19 $PY src/main.py -m "seed=$seeds" $COMMON "$@" \
    hydra.sweep.dir=$STORE/multirun/study-earned-$name
  echo "$name (seeds $seeds): $(( $(date +%s) - t0 )) s" >> $STORE/docs/results/earned/wall_times.txt
}
DISTILL="targets.actions=all policy.distill=true eval.select_gamma=1.0"
case ${1:-} in
  screen)
    sweep window "range(5)" mode=max variant=window targets.max=window targets.window=10
    sweep decayed "range(5)" mode=max variant=decayed targets.max=decayed targets.decay=0.8
    sweep best_policy "range(5)" mode=max variant=best_policy targets.max=best_policy
    ;;
  policy)
    sweep distill "range(5)" mode=max $DISTILL variant=distill
    sweep distill-seeds5-9 "range(5,10)" mode=max $DISTILL variant=distill
    ;;
  compare)  # the baseline with the same policy lever; the distilled policy with the stability levers
    sweep baseline-distill "range(10)" mode=baseline $DISTILL variant=baseline_distill
    sweep distill-levers "range(10)" mode=max $DISTILL network.average=5 network.head=per_action \
      variant=distill_levers
    ;;
  screen50)  # the best target rule of the screen at the screening length, seeds 0-9
    sweep decayed-50 "range(10)" mode=max variant=decayed_50 targets.max=decayed \
      targets.decay=0.8 iterations=50
    ;;
  final)  # the final candidate (the distilled policy) at the paper's 100 iterations
    sweep distill-100 "range(10)" mode=max $DISTILL iterations=100 variant=distill_100
    ;;
  report)
    A="$PY src/analyze.py --experiment qmax-earned --group-by variant --no-log --no-register"
    # the screen at e0c9116 (best_policy seed 4 failed there and ran at 1d8253a: left out here)
    $A --filter code_version=1181b354b0b5 --out docs/results/earned/screen \
      $(for v in window decayed best_policy; do echo --sweep $STORE/multirun/study-earned-$v; done)
    $A --out docs/results/earned/policy \
      $(for v in distill distill-seeds5-9; do
          echo --sweep $STORE/multirun/study-earned-$v; done)
    $A --out docs/results/earned/compare \
      $(for v in baseline-distill distill-levers; do
          echo --sweep $STORE/multirun/study-earned-$v; done)
    $A --out docs/results/earned/final --sweep $STORE/multirun/study-earned-distill-100 \
      --sweep $STORE/multirun/study-earned-decayed-50
    $PY docs/results/earned/table.py > docs/results/earned/table.md
    ;;
  *) echo "usage: $0 screen|policy|compare|screen50|final|report" >&2; exit 2 ;;
esac
