#!/usr/bin/env bash
# SoftGrasp, six training seeds, closed loop: the checkpoints of recipes/sim_softgrasp_act1.toml
# evaluated executing 2 actions per chunk on the fresh seeds (written and committed after
# docs/results/softgrasp_horizon/ showed 2 steps let seeds 0 and 2 reach the privileged expert, and
# before any checkpoint evaluated here existed).
#
#   docs/results/softgrasp_act1/run_n2.sh RUN       # RUN: the --out directory of sim_softgrasp_act1
#
# moss_tactile seeds 3-5 and moss_tactile_act1 seeds 0-5, 100 episodes on seeds 400000-400099,
# --n-action-steps 2, flow noise 'call'; moss_tactile seeds 0-2 (the same checkpoints as
# sim_softgrasp's) were measured so in docs/results/softgrasp_horizon/.  All reported.
set -euo pipefail
run=${1:?usage: run_n2.sh RUN (the experiment --out directory)}
out=$(dirname "$0")
for job in moss_tactile_s3 moss_tactile_s4 moss_tactile_s5 moss_tactile_act1_s0 moss_tactile_act1_s1 \
           moss_tactile_act1_s2 moss_tactile_act1_s3 moss_tactile_act1_s4 moss_tactile_act1_s5; do
  target="$out/${job}_n2.json"
  [ -f "$target" ] && continue
  moss eval "$run/runs/$job/final" --task SoftGrasp --episodes 100 --seed 400000 --workers 2 \
    --n-action-steps 2 --out "$target"
done
