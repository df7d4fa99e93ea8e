#!/usr/bin/env bash
# The navigation levers' screening (reports/navigation/README.md): MJOLNIR-o at the
# reduced-40k budget, each lever alone against a control without it, training seeds 1 and 2.
#
#   scripts/navigation_screening.sh train LEVER SEED   one training (resumes an interrupted one)
#   scripts/navigation_screening.sh readout            every finished training's test runs and tables
#   scripts/navigation_screening.sh goal               the full-budget lever agents against the shipped ones
#
# The control of seed K is the kept checkpoint of runs/seeds/mjolnir-o/seed-K (the `reduced`
# training of issue 29) at its 40k validation, copied to runs/nav/control-sK/: the checkpoint
# `ditaeval train --preset reduced-40k --seed K` keeps (the run cut at 40k episodes is the
# longer run's first 40k; tests/test_navigation_levers.py). Trainings write runs/nav/LEVER-sK/,
# test runs runs/nav-test/{own,oracle}/LEVER-sK/ (the tables name a run by its folder); the
# tables go to reports/navigation/, with verdict.md (scripts/navigation_verdict.py: the rule
# applied), val_sr.png (each lever's validation curves against the control's) and trainings.md:
# how each finished training was made (its GCN GEMMs' dtype follows the machine under
# `gcn_precision auto`, so arms trained on different machines show it).
set -euo pipefail
cd "$(dirname "$0")/.."

declare -A SETTING=(  # each arm's `ditaeval train --set` settings, space-separated
  [feedback]="action_feedback=true"
  [horizon]="long_horizon_share=0.5"
  [symmetry]="mirror_share=0.5"
  [cost]="blocked_move_penalty=-0.05"
)
LEVERS="feedback horizon symmetry cost"
SEEDS="1 2"

train_lever() {
  local lever=$1 seed=$2 out="runs/nav/$1-s$2"
  [ -n "${SETTING[$lever]:-}" ] || { echo "unknown lever $lever: use one of $LEVERS" >&2; exit 2; }
  if [ -f "$out/training.json" ]; then echo "$out: finished"; return; fi
  local resume=() sets=() setting settings
  [ -f "$out/resume.pt" ] && resume=(--resume)
  read -ra settings <<< "${SETTING[$lever]}"  # an arm of several settings
  for setting in "${settings[@]}"; do sets+=(--set "$setting"); done
  ditaeval train --agent mjolnir-o --preset reduced-40k --seed "$seed" "${sets[@]}" \
    --out "$out" "${resume[@]}"
}

failures_of() {  # RUN: its `ditaeval failures` files, made again only where the run is newer
  [ "$1/failures.png" -nt "$1/episodes.jsonl" ] || ditaeval failures "$1"  # failures.png: written last
}

# The agent's own stop and the oracle stop on the 1000 test episodes, and their failures.
test_runs() {
  local policy="runs/nav/$1/policy.safetensors"
  ditaeval run --split test --agent mjolnir-o --policy "$policy" --out "runs/nav-test/own/$1" --resume
  ditaeval run --split test --agent mjolnir-o+oracle-stop --policy "$policy" --out "runs/nav-test/oracle/$1" --resume
  failures_of "runs/nav-test/oracle/$1"
}

trained() {  # ARM SEED: whether its checkpoint is final
  if [ "$1" = control ]; then [ -f "runs/nav/control-s$2/policy.safetensors" ]
  else [ -f "runs/nav/$1-s$2/training.json" ]; fi
}

arm_seeds() {  # ARM: its trained seeds, in order, as long as they run with the control's
  local seed out=""
  for seed in $SEEDS; do
    trained control "$seed" && trained "$1" "$seed" || break
    out="$out $seed"
  done
  echo $out
}

# Every arm with a trained seed; an arm's seed k is paired with the control's seed k, so an arm
# enters with the seeds it shares with the control from seed 1 on (one seed: per seed only).
readout() {
  local arm seed seeds methods_own=() methods_oracle=() runs rows=() curves=()
  [ -n "$(arm_seeds control)" ] || { echo "no control yet: runs/nav/control-s1/" >&2; exit 2; }
  mkdir -p reports/navigation
  # The shipped MJOLNIR-o (seed 0, the full `reduced` budget) as the reference row.
  ditaeval run --split test --agent mjolnir-o --out runs/mjolnir-o-test-s0 --resume
  ditaeval run --split test --agent mjolnir-o+oracle-stop --out runs/mjolnir-o+oracle-stop-test-s0 --resume
  failures_of runs/mjolnir-o+oracle-stop-test-s0
  rows+=("shipped (seed 0, 120k)=runs/mjolnir-o-test-s0,runs/mjolnir-o+oracle-stop-test-s0")
  for arm in control $LEVERS; do
    seeds=$(arm_seeds "$arm")
    [ -n "$seeds" ] || continue
    for seed in $seeds; do
      test_runs "$arm-s$seed"
      rows+=("$arm-s$seed=runs/nav-test/own/$arm-s$seed,runs/nav-test/oracle/$arm-s$seed")
    done
    runs=$(for seed in $seeds; do printf 'runs/nav-test/own/%s-s%s,' "$arm" "$seed"; done)
    runs=${runs%,}
    methods_own+=(--method "$arm=$runs")
    methods_oracle+=(--method "$arm=${runs//\/own\//\/oracle\/}")
    curves+=("$arm=$(for seed in $seeds; do printf 'runs/nav/%s-s%s,' "$arm" "$seed"; done)")
  done
  ditaeval table "${methods_own[@]}" --against control --out reports/navigation/screening-own.md
  ditaeval table "${methods_oracle[@]}" --against control --out reports/navigation/screening-oracle.md
  python scripts/navigation_table.py "${rows[@]}" > reports/navigation/screening.md
  python scripts/navigation_verdict.py reports/navigation/screening-oracle.json > reports/navigation/verdict.md
  # Validation SR over training, a panel per lever with the control's seeds (one arm: no panel).
  [ ${#curves[@]} -lt 2 ] || python scripts/plot_seeds.py --against control reports/navigation/val_sr.png "${curves[@]}"
  trainings
}

# The finished trainings behind the arms: the levers' runs and the control's `reduced` run.
trainings() {
  local folders=() folder
  for folder in runs/seeds/mjolnir-o/seed-* runs/nav/*-s*; do
    [ -f "$folder/training.json" ] && folders+=("$folder")
  done
  [ ${#folders[@]} -gt 0 ] || return 0
  python scripts/seed_trainings.py "${folders[@]}" > reports/navigation/trainings.md
}

# The lever that passed, trained at the full budget (the agents mjolnir-o+horizon and
# dita+horizon, checkpoints/*+horizon/), against the shipped paper agents on the same test
# episodes: the table's rows (a DITA policy's oracle stop: mjolnir-o+oracle-stop over its
# policy), each pair compared (McNemar), the lever's seed 0 beside the paper agents' three
# seeds, the goal checked (scripts/navigation_goal.py) and the validation curves.
goal() {
  full_budget_runs
  full_budget_reports
}

full_budget_runs() {  # every test run the goal's reports read, with their failures
  local agent seed judge
  for agent in mjolnir-o mjolnir-o+oracle-stop dita mjolnir-o+horizon mjolnir-o+horizon+oracle-stop dita+horizon; do
    ditaeval run --split test --agent "$agent" --out "runs/$agent-test-s0" --resume
  done
  for agent in dita dita+horizon; do
    ditaeval run --split test --agent mjolnir-o+oracle-stop --policy "checkpoints/$agent/policy.safetensors" \
      --out "runs/nav-test/oracle/$agent" --resume
    failures_of "runs/nav-test/oracle/$agent"
  done
  for agent in mjolnir-o+oracle-stop mjolnir-o+horizon+oracle-stop dita+horizon; do failures_of "runs/$agent-test-s0"; done
  for agent in mjolnir-o dita; do  # the paper agents' seeds 1 and 2, as scripts/seed_reports.sh runs them
    for seed in 1 2; do
      judge=()
      [ "$agent" = dita ] && judge=(--judge "checkpoints/seeds/dita/seed-$seed/judge.safetensors")
      ditaeval run --split test --agent "$agent" --policy "checkpoints/seeds/$agent/seed-$seed/policy.safetensors" \
        "${judge[@]}" --out "runs/$agent-test-s$seed" --resume
    done
  done
}

full_budget_reports() {
  local agent methods=()
  python scripts/navigation_table.py \
    "MJOLNIR-o (shipped)=runs/mjolnir-o-test-s0,runs/mjolnir-o+oracle-stop-test-s0" \
    "MJOLNIR-o + horizon=runs/mjolnir-o+horizon-test-s0,runs/mjolnir-o+horizon+oracle-stop-test-s0" \
    "DITA (shipped)=runs/dita-test-s0,runs/nav-test/oracle/dita" \
    "DITA + horizon=runs/dita+horizon-test-s0,runs/nav-test/oracle/dita+horizon" > reports/navigation/full-budget.md
  ditaeval compare runs/mjolnir-o-test-s0 runs/mjolnir-o+horizon-test-s0 --out reports/navigation/compare-mjolnir-o.md
  ditaeval compare runs/mjolnir-o+oracle-stop-test-s0 runs/mjolnir-o+horizon+oracle-stop-test-s0 \
    --out reports/navigation/compare-mjolnir-o+oracle-stop.md
  ditaeval compare runs/dita-test-s0 runs/dita+horizon-test-s0 --out reports/navigation/compare-dita.md
  for agent in mjolnir-o dita; do
    methods+=(--method "$agent=runs/$agent-test-s0,runs/$agent-test-s1,runs/$agent-test-s2"
              --method "$agent+horizon=runs/$agent+horizon-test-s0")
  done
  ditaeval table "${methods[@]}" --out reports/navigation/full-budget-seeds.md
  python scripts/navigation_goal.py runs/mjolnir-o+horizon+oracle-stop-test-s0 runs/dita+horizon-test-s0 \
    runs/mjolnir-o+oracle-stop-test-s0 > reports/navigation/goal.md
  python scripts/plot_seeds.py reports/navigation/full_budget_val_sr.png \
    "MJOLNIR-o=checkpoints/mjolnir-o,checkpoints/seeds/mjolnir-o/seed-1,checkpoints/seeds/mjolnir-o/seed-2" \
    "MJOLNIR-o + horizon=checkpoints/mjolnir-o+horizon" \
    "DITA=checkpoints/dita,checkpoints/seeds/dita/seed-1,checkpoints/seeds/dita/seed-2" \
    "DITA + horizon=checkpoints/dita+horizon"
}

case "${1:-}" in
  train) train_lever "$2" "$3" ;;
  readout) readout ;;
  goal) goal ;;
  *) sed -n 2,13p "$0"; exit 2 ;;
esac
