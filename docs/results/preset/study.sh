#!/usr/bin/env bash
# One setting on every problem: the preset experiment=offline, unchanged, on every problem and
# data regime, on run seeds it was not chosen on (10-14; 10-19 on cart-pole's random data: the
# screens used 0-4), beside d3rlpy's five discrete algorithms on the same transitions (each
# regime's dataset has seed 0 whatever the run seed, so every run of a cell learns from the same
# transitions and the same learned model). Every sweep goes into the MLflow experiment
# qmax-preset-<env>, each cell into its own sweep folder; resume=auto carries an interrupted
# sweep on, so a phase is relaunched with the same command until it is whole.
#
# STORE (default: this checkout) holds mlflow.db, data/ and multirun/; PY the Python. From a
# frozen copy of the code while the checkout is edited (as docs/results/offline/study.sh):
#   git worktree add -f ../qmax-preset HEAD
#   STORE=/somewhere PY="env PYTHONPATH=$(realpath ../qmax-preset)/src $PWD/.venv/bin/python" \
#     ../qmax-preset/docs/results/preset/study.sh qmax
set -euo pipefail
STORE=$(realpath "${STORE:-$(dirname "$0")/../../..}")
cd "$(dirname "$0")/../../.."
py=${PY:-.venv/bin/python}
sweeps=$STORE/multirun
where=(tracking.uri=sqlite:///$STORE/mlflow.db dataset.cache_dir=$STORE/data/cache)
# cells: ENV:REGIME:SEEDS (the regimes each problem has; mountain car's random data never reaches
# its goal, so it has none there)
cells=${CELLS:-"acrobot:random:10-14 acrobot:expert:10-14 acrobot:mixed:10-14
  mountaincar:expert:10-14 mountaincar:mixed:10-14 mountaincar:medium:10-14
  cartpole:random:10-19 cartpole:expert:10-14 cartpole:mixed:10-14 cartpole:medium:10-14"}
phase=${1:?usage: study.sh qmax|peers|report [OVERRIDES...]}
shift  # the rest: more overrides of every sweep of the phase (e.g. hydra/launcher=basic)
case $phase in
  qmax)
    for cell in $cells; do
      IFS=: read -r env regime seeds <<<"$cell"
      $py src/main.py -m experiment=offline env=$env dataset=$regime \
        "seed=range(${seeds%-*},$((${seeds#*-} + 1)))" tracking.experiment=qmax-preset-$env \
        "${where[@]}" hydra.sweep.dir=$sweeps/preset-$env-$regime "$@"
    done ;;
  # the peers on the cells whose transitions they have not run on in the offline study (there:
  # cart-pole's four regimes and acrobot's random and expert data, seeds 0-4), 5 seeds each
  # (PEER_SEEDS: fewer first, e.g. "0 1 2" on every cell, then "3 4")
  peers)
    for cell in ${PEER_CELLS:-acrobot:mixed mountaincar:expert mountaincar:mixed mountaincar:medium}; do
      IFS=: read -r env regime <<<"$cell"
      ENV=$env EXPERIMENT=qmax-preset-$env SCORE_ARGS="${where[*]}" \
        docs/results/offline/peers.sh "$regime" ${PEER_SEEDS:-0 1 2 3 4}
    done ;;
  report)
    for cell in $cells; do
      IFS=: read -r env regime seeds <<<"$cell"
      [[ -d $sweeps/preset-$env-$regime ]] || continue
      $py src/analyze.py --experiment qmax-preset-$env --tracking-uri "sqlite:///$STORE/mlflow.db" \
        --no-log --no-register --sweep "$sweeps/preset-$env-$regime" \
        --out docs/results/preset/$env-$regime
    done ;;
  *) echo "unknown phase $phase" >&2; exit 2 ;;
esac
