#!/usr/bin/env bash
# The search study: Optuna over qmax's own settings on mountain car's medium data, where the
# preset (experiment=offline) works in 1 / 5 runs, scored by the offline metric alone; then the
# best trial's settings and the preset on held-out run seeds 10-14, scored by the simulator.
#   git worktree add -f ../qmax-search HEAD
#   STORE=/somewhere WORKTREE=../qmax-search docs/results/search/study.sh search
#   ... study.sh copy      # the study's trials into trials.jsonl beside this script (commit it)
#   ... study.sh report    # the trials' report (every trial's selected, final and best success)
#   ... study.sh seed0     # the preset on the search's run seed 0
#   BEST="network.hidden=[64] ..." ... study.sh heldout   # the best trial's values and the preset
#   (BEST_NAME=best13: another trial's values into their own sweep, search-heldout-best13)
#   ... study.sh heldout-report
# Resumable: rerun a phase. A fresh machine continues the search from the committed journal:
#   ... STORAGE=journal:$PWD/docs/results/search/trials.jsonl study.sh search
set -euo pipefail
here=$(realpath "$(dirname "$0")")
store=$(realpath "${STORE:?set STORE: where mlflow.db, the data cache and the sweep folders go}")
wt=$(realpath "${WORKTREE:?set WORKTREE: a frozen copy of the code}")
venv=$(realpath "$here/../../../.venv")
study=mountaincar-medium
storage=${STORAGE:-sqlite:///$store/optuna.db}
trials=${TRIALS:-30}
cd "$wt"
py="env PYTHONPATH=$wt/src $venv/bin/python"
where="tracking.uri=sqlite:///$store/mlflow.db dataset.cache_dir=$store/cache"
base="env=mountaincar dataset=medium experiment=offline"
select="eval.select_horizon=200 eval.select_gamma=1.0"  # the search's objective, logged
case ${1:?usage: study.sh search|copy|report|seed0|heldout|heldout-report} in
  search)  # one trial at a time (seed 0 of the runs; the data's seed is 0 in every run)
    # shellcheck disable=SC2086
    $py src/search.py --study $study --trials "$trials" --storage "$storage" -- $base seed=0 \
      $where tracking.experiment=qmax-search ;;
  copy)
    $py src/search.py --study $study --storage "$storage" --copy-to "journal:$here/trials.jsonl" ;;
  report)
    $py src/analyze.py --experiment qmax-search --tracking-uri "sqlite:///$store/mlflow.db" \
      --no-log --no-register --sweep "$wt/multirun/search-$study" \
      --select-by policy_value_select --out "$here/$study-trials" \
      --group-by fit.patience network.average network.hidden optimizer.lr policy.patience \
      rollout.horizon ;;  # a trial a group
  seed0)  # the preset on the search's own run seed: its objective beside the trials'
    # shellcheck disable=SC2086
    $py src/main.py -m $base seed=0 $select hydra/launcher=basic $where \
      tracking.experiment=qmax-search-heldout hydra.sweep.dir="$store/multirun/search-seed0-preset" ;;
  heldout)  # the preset (its own selection logged beside the search's) and the best trial
    # shellcheck disable=SC2086
    $py src/main.py -m $base "seed=range(10,15)" $select hydra/launcher=basic $where \
      tracking.experiment=qmax-search-heldout hydra.sweep.dir="$store/multirun/search-heldout-preset"
    # shellcheck disable=SC2086
    $py src/main.py -m $base "seed=range(10,15)" $select ${BEST:?set BEST: the best trial\'s values} \
      hydra/launcher=basic $where tracking.experiment=qmax-search-heldout \
      hydra.sweep.dir="$store/multirun/search-heldout-${BEST_NAME:-best}" ;;
  heldout-report)
    for cell in seed0-preset heldout-preset heldout-best heldout-best13; do
      [[ -d $store/multirun/search-$cell ]] || continue
      for rule in policy_value policy_value_select; do
        $py src/analyze.py --experiment qmax-search-heldout --tracking-uri "sqlite:///$store/mlflow.db" \
          --no-log --no-register --sweep "$store/multirun/search-$cell" \
          --select-by $rule --out "$here/$cell-$rule"
      done
    done ;;
  *) echo "study.sh: unknown phase $1" >&2; exit 2 ;;
esac
