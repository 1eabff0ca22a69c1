#!/usr/bin/env bash
# SoftGrasp: do fewer open-loop steps per chunk let the policy that feels the cup reach the
# privileged expert?  (issue 9 item 3, round 6; written and committed before any of these ran)
#
#   docs/results/softgrasp_horizon/run.sh RUN        # RUN: the three-seed run of recipes/sim_softgrasp.toml
#
# Why: the tactile policy's small-cup drops turn the grip to HOLD 4-8 steps into a chunk planned
# before any touch (docs/results/softgrasp_diagnosis/dropped.py), which a re-plan after 4 or 2 steps
# could overrule once the pads have felt nothing.  Every checkpoint of the run (base and
# moss_tactile, training seeds 0-2; the same weights, no retraining), executing 4 and 2 of the
# planned actions per chunk (the experiment executed 8), 100 episodes on seeds 400000-400099 (the
# fresh seeds of docs/results/softgrasp_noise, where the 8-step rows were measured), flow noise
# 'call' (the default).  All twelve results are reported, whichever setting wins; the wall time of
# each evaluation goes to timings.tsv (the machine runs nothing else meanwhile).  Seed 0's two
# checkpoints are also re-run at 8 steps, last, for the time side by side (and as a check that the
# stored 8-step results repeat).
set -euo pipefail
run=${1:?usage: run.sh RUN (the experiment --out directory)}
out=$(dirname "$0")
for steps in 4 2 8; do
  for variant in base moss_tactile; do
    for seed in 0 1 2; do
      [ "$steps" = 8 ] && [ "$seed" != 0 ] && continue
      target="$out/${variant}_s${seed}_n${steps}.json"
      [ -f "$target" ] && continue
      start=$(date +%s)
      moss eval "$run/runs/${variant}_s${seed}/final" --task SoftGrasp --episodes 100 --seed 400000 \
        --workers 2 --n-action-steps "$steps" --out "$target"
      printf '%s\t%s\t%s\t%s\n' "$variant" "$seed" "$steps" "$(( $(date +%s) - start ))" >> "$out/timings.tsv"
    done
  done
done
