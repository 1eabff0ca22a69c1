#!/usr/bin/env bash
# SoftGrasp: does the policy's sampling-noise mode decide the small-cup drops?  (round 6, after the
# three-seed run; written and committed before any of these evaluations ran)
#
#   docs/results/softgrasp_noise/run.sh RUN          # RUN: the three-seed run of recipes/sim_softgrasp.toml
#
# Every checkpoint of the run (base and moss_tactile, training seeds 0-2), both noise modes
# ('call': new flow noise at every re-plan, the default the experiment used; 'episode': one x_0 per
# episode), 100 episodes on seeds 400000-400099, disjoint from the experiment's 300000-300099 and
# from collection.  All twelve results are reported, whichever mode wins.
set -euo pipefail
run=${1:?usage: run.sh RUN (the experiment --out directory)}
out=$(dirname "$0")
for variant in base moss_tactile; do
  for seed in 0 1 2; do
    for noise in call episode; do
      target="$out/${variant}_s${seed}_${noise}.json"
      [ -f "$target" ] && continue
      moss eval "$run/runs/${variant}_s${seed}/final" --task SoftGrasp --episodes 100 --seed 400000 \
        --workers 2 --noise "$noise" --out "$target"
    done
  done
done
