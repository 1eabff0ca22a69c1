#!/usr/bin/env bash
# FragileGrasp (issue 9 item 2, unmet: the learned base 20.3 % on the fresh seeds against the blind
# expert's 49 %, crushing 116 of 156 large eggs and dropping 111 of 144 small ones, where the blind
# expert commits to one guess): does the base average the two grips inside one sample, because four
# Euler steps (gr00t_n15's num_inference_steps) cannot carry a sample from the noise into one mode of
# a bimodal chunk?  One flow noise per episode did not help (19.7 %), which rules out re-drawing the
# mode at each re-plan and leaves the sampler.  Written and committed before any of these ran, after
# docs/results/fragile_closed_loop/.
#
#   docs/results/fragile_steps/run.sh TABLE1      # TABLE1: the decisive run (recipes/sim_table1.toml)
#
# The decisive run's gr00t_n15 bases, training seeds 0-2 (the weights of fragile_closed_loop/), 100
# FragileGrasp episodes each on the fresh seeds 400000-400099, 8 actions per chunk, new flow noise
# per re-plan, at 16 and 64 integration steps (`moss eval --num-steps`; 4 is the reference,
# fragile_closed_loop/base_s*_n8_call.json).  Fixed before the run, all reported: a setting meets
# item 2 on FragileGrasp when the pooled base holds at least 0.9 x the blind expert's 49/100 on these
# seeds (133 of 300 episodes).
set -euo pipefail
run=${1:?usage: run.sh TABLE1 (the --out directory of the decisive experiment)}
out=$(dirname "$0")
for steps in 16 64; do
  for seed in 0 1 2; do
    target="$out/base_s${seed}_k${steps}.json"
    [ -f "$target" ] && continue
    moss eval "$run/runs/base_s${seed}/final" --task FragileGrasp --episodes 100 --seed 400000 --workers 2 \
      --n-action-steps 8 --num-steps "$steps" --out "$target"
  done
done
