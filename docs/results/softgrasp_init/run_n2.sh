#!/usr/bin/env bash
# SoftGrasp, ten training seeds, closed loop: the new checkpoints of recipes/sim_softgrasp_init.toml
# evaluated executing 2 actions per chunk on the fresh seeds (written and committed with that recipe,
# before any checkpoint evaluated here existed).
#
#   docs/results/softgrasp_init/run_n2.sh RUN       # RUN: the --out directory of sim_softgrasp_init
#
# moss_tactile seeds 6-9 and moss_tactile_copy seeds 0-9, 100 episodes on seeds 400000-400099,
# --n-action-steps 2, flow noise 'call'; moss_tactile seeds 0-5 (the same checkpoints as
# sim_softgrasp_act1's) were measured so in docs/results/softgrasp_horizon/ and softgrasp_act1/.
# All reported.
set -euo pipefail
run=${1:?usage: run_n2.sh RUN (the experiment --out directory)}
out=$(dirname "$0")
for job in moss_tactile_copy_s0 moss_tactile_copy_s1 moss_tactile_copy_s2 moss_tactile_copy_s3 \
           moss_tactile_copy_s4 moss_tactile_copy_s5 moss_tactile_copy_s6 moss_tactile_copy_s7 \
           moss_tactile_copy_s8 moss_tactile_copy_s9 moss_tactile_s6 moss_tactile_s7 moss_tactile_s8 \
           moss_tactile_s9; do
  target="$out/${job}_n2.json"
  [ -f "$target" ] && continue
  moss eval "$run/runs/$job/final" --task SoftGrasp --episodes 100 --seed 400000 --workers 2 \
    --n-action-steps 2 --out "$target"
done
