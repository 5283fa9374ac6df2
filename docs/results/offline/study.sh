#!/usr/bin/env bash
# The offline study: qmax on a learned model (no simulator in the loop; the true equations only
# score the policies) against d3rlpy's algorithms on the same transitions. Every sweep goes into
# the MLflow experiment qmax-offline, each into its own sweep folder, and resume=auto (the
# default) carries an interrupted sweep on where it stopped. Run the phases in order; each is
# a separate command so that a session can run as many as it has time for.
#
# STORE (default: this checkout) is where mlflow.db, data/ and multirun/ live, and PY the Python
# (default: .venv/bin/python), so that a frozen copy of the code can run the sweeps while the
# worktree is edited (the runs' identity includes the hashed rooms' code version:
# `python -c "from qmax.experiment import identity; print(identity.code_version())"`), e.g. from the worktree:
#   mkdir ../qmax-study && git archive HEAD | tar -x -C ../qmax-study
#   STORE=$PWD PY="env PYTHONPATH=$(realpath ../qmax-study)/src $PWD/.venv/bin/python" \
#     nice -n 19 ../qmax-study/docs/results/offline/study.sh headline
# (peers.sh runs from the worktree: the peers' scoring does not touch the qmax runs.)
# REPORTS (default: docs/results/offline) is where `report` writes: a study continued in a new
# store (its machine's store lost) writes its part there, e.g. REPORTS=docs/results/offline/part2,
# and table.py takes every part's runs together (a run in two parts must agree).
set -euo pipefail
STORE=$(realpath "${STORE:-$(dirname "$0")/../../..}")
cd "$(dirname "$0")/../../.."
py=${PY:-.venv/bin/python}
sweeps=$STORE/multirun
reports=${REPORTS:-docs/results/offline}
where=(tracking.uri=sqlite:///$STORE/mlflow.db dataset.cache_dir=$STORE/data/cache)
common=(dynamics=learned tracking.experiment=qmax-offline "${where[@]}")
# the two levers, each one setting on every regime: max mode's most reliable stability variant
# (docs/studies/stability2.md) and the distilled policy (docs/studies/earned.md)
averaged=(mode=max network.average=5 network.head=per_action variant=average_per_action)
distilled=(mode=max targets.actions=all policy.distill=true eval.select_gamma=1.0 variant=distill)
phase=${1:?usage: study.sh headline|variants|variants_regimes|distill|distill_regimes|learned_rt|regimes|acrobot|distill_acrobot|sizes|peers|peers_acrobot|peers_sizes|report}
case $phase in
  # 1. the headline: the paper's 20k random cart-pole transitions, the env's known reward and
  #    termination, baseline and max, seeds 0-9, 50 iterations (max mode's targets level off
  #    within ~10)
  headline)
    $py src/main.py -m 'seed=range(10)' mode=baseline,max iterations=50 "${common[@]}" \
      hydra.sweep.dir=$sweeps/offline-random ;;
  # 2. the most reliable stability variant (docs/studies/stability2.md: network.average=5 with
  #    the per-action head) and fqi's best remedy (docs/studies/remedies.md: clipped double Q);
  #    fqi runs the paper's 100 iterations, as in that study: its bootstrapped targets rise at
  #    every iteration (by about gamma^i: after 50 iterations at 1 - 0.99^50 = 40 % of their
  #    limit), and its iterations are cheap (~2 s: no rollouts in the targets)
  variants)
    $py src/main.py -m 'seed=range(10)' "${averaged[@]}" iterations=50 "${common[@]}" \
      hydra.sweep.dir=$sweeps/offline-variants
    $py src/main.py -m 'seed=range(10)' mode=fqi fqi.double=true variant=fqi_double \
      iterations=100 "${common[@]}" hydra.sweep.dir=$sweeps/offline-fqi ;;
  # 2a. the stability variant on the data where max mode does worst (mixed, expert), then on
  #     medium; 5 seeds, 30 iterations, each regime's into its own sweep folder beside the regime's
  variants_regimes)
    for regime in mixed expert medium; do
      $py src/main.py -m 'seed=range(5)' "${averaged[@]}" dataset=$regime iterations=30 \
        "${common[@]}" hydra.sweep.dir=$sweeps/offline-$regime-variants
    done ;;
  # 2b. the distilled policy (docs/studies/earned.md: max mode's most reliable variant on the
  #     true equations), all-action targets on the learned model (2x the rollouts), 30 iterations
  distill)
    $py src/main.py -m 'seed=range(10)' "${distilled[@]}" iterations=30 "${common[@]}" \
      hydra.sweep.dir=$sweeps/offline-distill ;;
  # 2c. the distilled policy on the other cart-pole regimes, the expert's first (where qmax's
  #     plain modes trail the peers; 5 seeds, 30 iterations)
  distill_regimes)
    for regime in expert mixed medium; do
      $py src/main.py -m 'seed=range(5)' "${distilled[@]}" dataset=$regime iterations=30 \
        "${common[@]}" hydra.sweep.dir=$sweeps/offline-$regime-distill
    done ;;
  # 3. env=none-style: the reward and the termination learned too
  learned_rt)
    $py src/main.py -m 'seed=range(5)' mode=baseline,max dynamics.reward=learned \
      dynamics.termination=learned variant=learned_rt iterations=30 "${common[@]}" \
      hydra.sweep.dir=$sweeps/offline-learned-rt ;;
  # 4. the other data regimes, 5 seeds, 30 iterations
  #    (each into its own sweep folder, the report's unit)
  regimes)
    for regime in medium expert mixed; do
      $py src/main.py -m 'seed=range(5)' mode=baseline,max dataset=$regime iterations=30 \
        "${common[@]}" hydra.sweep.dir=$sweeps/offline-$regime
    done ;;
  # 5. acrobot: random data and the expert's
  acrobot)
    for regime in random expert; do
      $py src/main.py -m 'seed=range(5)' env=acrobot mode=baseline,max dataset=$regime \
        iterations=30 dynamics=learned tracking.experiment=qmax-offline-acrobot "${where[@]}" \
        hydra.sweep.dir=$sweeps/offline-acrobot-$regime
    done ;;
  # 5a. the distilled policy on acrobot, its expert's data first (where qmax trails the peers)
  distill_acrobot)
    for regime in expert random; do
      $py src/main.py -m 'seed=range(5)' env=acrobot "${distilled[@]}" dataset=$regime \
        iterations=30 dynamics=learned tracking.experiment=qmax-offline-acrobot "${where[@]}" \
        hydra.sweep.dir=$sweeps/offline-acrobot-$regime-distill
    done ;;
  # 6. the data-size curve on random data, 3 seeds
  sizes)
    $py src/main.py -m 'seed=range(3)' mode=max dataset.size=2000,5000,100000 \
      iterations=30 "${common[@]}" hydra.sweep.dir=$sweeps/offline-sizes ;;
  # 7. the peers (docs/results/offline/peers.sh: export, train, score), 5 seeds per regime
  peers)
    for regime in random medium expert mixed; do
      docs/results/offline/peers.sh "$regime" 0 1 2 3 4
    done ;;
  # 7a. acrobot's peers, 5 seeds on each of its regimes (into qmax-offline-acrobot)
  peers_acrobot)
    for regime in random expert; do
      ENV=acrobot docs/results/offline/peers.sh "$regime" 0 1 2 3 4
    done ;;
  # 7b. the size curve's peer: the best peer of the headline on the other sizes, 3 seeds
  peers_sizes)
    for size in 2000 5000 100000; do
      SIZE=$size ALGOS=${ALGOS:-discrete_cql} docs/results/offline/peers.sh random 0 1 2
    done ;;
  # 8. the reports: each cart-pole regime's analysis by policy_value and by model_survival (the
  #    peers beside the runs; the series told apart by --group-by variant: on random data every
  #    series of phases 1-3 that has run, on the others the regime's sweep, its variant's and its
  #    distilled policy's), acrobot's, the size curve's (max mode and the peers grouped by the
  #    data size, the headline's seeds 0-2 as its 20k point), then the tables and the curve
  report)
    A=($py src/analyze.py --experiment qmax-offline --tracking-uri "sqlite:///$STORE/mlflow.db"
       --no-log --no-register)
    # existing NAME...: found=(--sweep <folder> ...) for each sweep folder this store has
    existing() {
      found=()
      for s in "$@"; do [[ ! -d $sweeps/$s ]] || found+=(--sweep "$sweeps/$s"); done
    }
    existing offline-random offline-distill offline-variants offline-fqi offline-learned-rt
    random=("${found[@]}")
    for by in policy_value model_survival; do
      suffix=$([ $by = policy_value ] || echo -survival)
      # (a part with no random-data sweep has no random report: analyze.py without --sweep
      # would take the newest sweep of any regime)
      [[ ${#random[@]} -eq 0 ]] || "${A[@]}" --select-by $by "${random[@]}" --group-by variant \
        --out "$reports/random$suffix"
      for regime in medium expert mixed; do
        existing offline-$regime offline-$regime-variants offline-$regime-distill
        [[ ${#found[@]} -eq 0 ]] || "${A[@]}" --select-by $by "${found[@]}" --group-by variant \
          --out "$reports/$regime$suffix"
      done
    done
    for regime in random expert; do
      existing offline-acrobot-$regime offline-acrobot-$regime-distill
      [[ ${#found[@]} -eq 0 ]] || "${A[@]}" --experiment qmax-offline-acrobot "${found[@]}" \
        --group-by variant --out "$reports/acrobot-$regime"
    done
    if [[ -d $sweeps/offline-sizes ]]; then
      existing offline-sizes offline-random  # the headline's runs where this part has them
      "${A[@]}" "${found[@]}" --mode max \
        --filter params.seed=0 --filter params.seed=1 --filter params.seed=2 \
        --group-by dataset.size --out "$reports/sizes"
      $py docs/results/offline/size_curve.py  # over every part (the 20k point: the headline's)
    fi
    $py docs/results/offline/table.py ;;
  *) echo "unknown phase $phase" >&2; exit 2 ;;
esac
