#!/usr/bin/env bash
# The peers of the offline study: d3rlpy's discrete algorithms on exactly the transitions of each
# data regime's qmax runs, scored by our evaluator into the runs' experiment. Resumable: a policy
# folder whose manifest says finished is not trained again, and a folder already scored is
# skipped by `score`. Needs `make peers` (.venv-peers).
#   docs/results/offline/peers.sh REGIME [SEEDS...]     e.g. peers.sh random 0 1 2 3 4
# Another data size of a regime (the size curve): SIZE=2000 ALGOS=discrete_cql peers.sh random 0 1 2
# Another environment's data (scored into its own experiment, qmax-offline-<env>):
#   ENV=acrobot peers.sh expert 0 1 2 3 4
# Into another study's experiment and store:
#   EXPERIMENT=qmax-preset-acrobot SCORE_ARGS=tracking.uri=sqlite:////abs/mlflow.db ENV=acrobot peers.sh mixed
# A variant of d3rlpy's defaults (its own policy folders and mode tags):
#   VARIANT=lr1e3_tu100 PARAMS="learning_rate=0.001 target_update_interval=100" \
#     ALGOS="dqn double_dqn discrete_cql discrete_bcq" peers.sh random 0
set -euo pipefail
cd "$(dirname "$0")/../../.."
regime=${1:?usage: peers.sh REGIME [SEEDS...]}
shift
seeds=${*:-0 1 2 3 4}
py=${PY:-.venv/bin/python}
case ${ENV:-cartpole} in  # a continuous action's env: d3rlpy's continuous algorithms
  pendulum|mountaincar_continuous) algos=${ALGOS:-cql iql td3_plus_bc bcq bc} ;;
  *) algos=${ALGOS:-dqn double_dqn discrete_cql discrete_bcq discrete_bc} ;;
esac
extra=()
if [[ -n ${VARIANT:-} ]]; then
  extra+=(--variant "$VARIANT")
  for p in ${PARAMS:-}; do extra+=(--param "$p"); done
fi
env=${ENV:-cartpole}
out=data/peers/$env-$regime${SIZE:+-n$SIZE}
experiment=qmax-offline
export_args=(dataset="$regime")
[[ $env = cartpole ]] || { experiment+=-$env; export_args+=(env="$env"); }
experiment=${EXPERIMENT:-$experiment}  # another study's experiment (docs/results/preset/study.sh)
[[ -z ${SIZE:-} ]] || export_args+=(dataset.size="$SIZE")
[[ -f $out/dataset.json ]] || $py src/peers.py export "${export_args[@]}" --out "$out"
for seed in $seeds; do
  for algo in $algos; do
    manifest=$out/policies/${algo}${VARIANT:+-$VARIANT}_seed$seed/manifest.json
    if [[ -f $manifest ]] && $py -c "import json,sys; sys.exit(0 if json.load(open('$manifest')).get('finished') else 1)"; then
      continue
    fi
    $py src/peers.py train "$out" --algorithm "$algo" --seed "$seed" "${extra[@]}"
  done
done
# SCORE_ARGS: more overrides of the scoring (e.g. tracking.uri=... of another study's store)
# shellcheck disable=SC2086
$py src/peers.py score "$out" tracking.experiment="$experiment" ${SCORE_ARGS:-}
