#!/usr/bin/env bash
# FragileGrasp alone, closed loop: recipes/sim_fragile.toml's checkpoints executing 2 actions per chunk
# on the experiment's seeds 400000+ (written and committed with that recipe, before any of its
# checkpoints existed).  All reported.
#
#   docs/results/fragile_single/run_n2.sh RUN [DIR]  # RUN: the --out directory of sim_fragile
#
# DIR (default: this folder) takes the results of another FragileGrasp-alone run with the same
# variants: docs/results/fragile_quiet/ for recipes/sim_fragile_quiet.toml.
set -euo pipefail
run=${1:?usage: run_n2.sh RUN [DIR] (the experiment --out directory, where the results go)}
out=${2:-$(dirname "$0")}
mkdir -p "$out"
for job in base_s0 base_s1 base_s2 moss_tactile_s0 moss_tactile_s1 moss_tactile_s2; do
  target="$out/${job}_n2.json"
  [ -f "$target" ] && continue
  moss eval "$run/runs/$job/final" --task FragileGrasp --episodes 100 --seed 400000 --workers 2 \
    --n-action-steps 2 --out "$target"
done
