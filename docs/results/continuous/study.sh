#!/usr/bin/env bash
# The continuous-action study: qmax's setting (experiment=offline, on the learned model and on the
# true equations) on the pendulum and the continuous mountain car, from random and from the
# expert's data, 5 seeds; each cell its own sweep folder in the experiment qmax-continuous-screen
# (the screen's 3 seeds are the study's first 3). Resumable: resume=auto skips the finished runs
# and carries an interrupted one on, so relaunch the same command.
#   git worktree add -f ../qmax-cont HEAD
#   STORE=/somewhere WORKTREE=../qmax-cont docs/results/continuous/study.sh
# CELLS: a subset, in order (default: every cell below); SEEDS: a Hydra sweep of seeds.
#   CELLS="pendulum-expert-offline" SEEDS="range(3,5)" ... study.sh
# The screen's extra cells (plain max mode and the baseline, 3 seeds): CELLS="pendulum-random-max
# pendulum-random-baseline pendulum-expert-max pendulum-expert-baseline".
set -u
store=${STORE:?set STORE: where mlflow.db, the data cache and the sweep folders go}
wt=$(realpath "${WORKTREE:?set WORKTREE: a frozen copy of the code}")
venv=$(realpath "$(dirname "$0")/../../../.venv")
seeds=${SEEDS:-range(5)}
cd "$wt"
py="env PYTHONPATH=$wt/src $venv/bin/python"
where="tracking.uri=sqlite:///$store/mlflow.db dataset.cache_dir=$store/cache hydra/launcher=basic"
overrides() {  # a cell's name -> its overrides: ENV-DATA-SETTING
  local env=${1%%-*} rest=${1#*-}
  local ds=${rest%%-*} setting=${rest#*-}
  echo -n "env=$env dataset=$ds "
  case $setting in
    offline-eq) echo "experiment=offline dynamics=equations dynamics.angles=null" ;;
    offline) echo "experiment=offline" ;;
    max) echo "mode=max iterations=30" ;;
    baseline) echo "mode=baseline iterations=30" ;;
    *) echo "study.sh: unknown setting $setting" >&2; exit 2 ;;
  esac
}
default_cells=""
for env in pendulum mountaincar_continuous; do
  for setting in offline-eq offline; do
    for ds in random expert; do default_cells+=" $env-$ds-$setting"; done
  done
done
for cell in ${CELLS:-$default_cells}; do
  args=$(overrides "$cell") || exit 2
  echo "== $cell: $args seed=$seeds ($(date -u +%FT%TZ))"
  # shellcheck disable=SC2086
  $py src/main.py -m $args "seed=$seeds" tracking.experiment=qmax-continuous-screen $where \
    hydra.sweep.dir="$store/multirun/$cell"
done
