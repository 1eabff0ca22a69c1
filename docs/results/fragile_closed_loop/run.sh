#!/usr/bin/env bash
# FragileGrasp (issue 9 item 2, unmet: the learned base 24 % against the blind expert's 45 %): does
# the base fall below the blind expert because it blends the two closing timings, re-drawing its
# flow noise at every re-plan, where the blind expert commits to one guess per episode?  Written and
# committed before any of these ran, after docs/results/softgrasp_horizon/.
#
#   docs/results/fragile_closed_loop/run.sh TABLE1      # TABLE1: the decisive run (recipes/sim_table1.toml)
#
# The decisive run's gr00t_n15 base, training seeds 0-2 (the same weights as docs/results/), 100
# FragileGrasp episodes each on the fresh seeds 400000-400099 (disjoint from collection and from
# the decisive run's and round 4's evaluation seeds), three executions fixed here:
#   n8_call     the default (8 actions per chunk, new flow noise per re-plan): the reference
#   n8_episode  one flow noise per episode (--noise episode): one timing per episode
#   n2_call     2 actions per chunk (what let SoftGrasp's tactile policy reach its expert)
# The scripted privileged and blind experts on the same seeds go to scripted.txt.  All reported.
set -euo pipefail
run=${1:?usage: run.sh TABLE1 (the --out directory of the decisive experiment)}
out=$(dirname "$0")
[ -f "$out/scripted.txt" ] || python -c "from moss_plugins.sim.demonstrators import success_rates as s; \
print(s('FragileGrasp', 100, 400000)); print(s('FragileGrasp', 100, 400000, blind=True))" > "$out/scripted.txt"
for seed in 0 1 2; do
  for mode in n8_call n8_episode n2_call; do
    target="$out/base_s${seed}_${mode}.json"
    [ -f "$target" ] && continue
    steps=${mode%%_*}; steps=${steps#n}
    moss eval "$run/runs/base_s${seed}/final" --task FragileGrasp --episodes 100 --seed 400000 --workers 2 \
      --n-action-steps "$steps" --noise "${mode##*_}" --out "$target"
  done
done
