#!/usr/bin/env bash
# The continuous-action screen: the pendulum's cells (3 seeds each), then the continuous mountain
# car's first runs, each cell its own sweep folder in the experiment qmax-continuous-screen.
# Resumable: resume=auto carries an interrupted sweep on, so relaunch the same command.
#   git worktree add -f ../qmax-cont HEAD
#   STORE=/somewhere WORKTREE=../qmax-cont docs/results/continuous/screen.sh
set -u
store=${STORE:?set STORE: where mlflow.db, the data cache and the sweep folders go}
wt=$(realpath "${WORKTREE:?set WORKTREE: a frozen copy of the code}")
venv=$(realpath "$(dirname "$0")/../../../.venv")
cd "$wt"
py="env PYTHONPATH=$wt/src $venv/bin/python"
where="tracking.uri=sqlite:///$store/mlflow.db dataset.cache_dir=$store/cache hydra/launcher=basic"
run() {  # name, overrides...
  local name=$1; shift
  # shellcheck disable=SC2086
  $py src/main.py -m "$@" tracking.experiment=qmax-continuous-screen $where \
    hydra.sweep.dir="$store/multirun/$name"
}
for ds in random expert; do
  run pendulum-$ds-offline-eq experiment=offline dynamics=equations dynamics.angles=null \
    env=pendulum dataset=$ds 'seed=range(3)'
  run pendulum-$ds-offline experiment=offline env=pendulum dataset=$ds 'seed=range(3)'
done
for ds in random expert; do
  run pendulum-$ds-max mode=max iterations=30 env=pendulum dataset=$ds 'seed=range(3)'
  run pendulum-$ds-baseline mode=baseline iterations=30 env=pendulum dataset=$ds 'seed=range(3)'
done
run mountaincar_continuous-random-max mode=max iterations=10 env=mountaincar_continuous \
  dataset=random seed=0
run mountaincar_continuous-expert-offline-eq experiment=offline dynamics=equations \
  dynamics.angles=null env=mountaincar_continuous dataset=expert seed=0
