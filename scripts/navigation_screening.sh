#!/usr/bin/env bash
# The navigation levers' screening (reports/navigation/README.md): MJOLNIR-o at the
# reduced-40k budget, each lever alone against a control without it, training seeds 1 and 2.
#
#   scripts/navigation_screening.sh train LEVER SEED   one training (resumes an interrupted one)
#   scripts/navigation_screening.sh readout            every finished training's test runs and tables
#
# The control of seed K is the kept checkpoint of runs/seeds/mjolnir-o/seed-K (the `reduced`
# training of issue 29) at its 40k validation, copied to runs/nav/control-sK/: the checkpoint
# `ditaeval train --preset reduced-40k --seed K` keeps (the run cut at 40k episodes is the
# longer run's first 40k; tests/test_navigation_levers.py). Trainings write runs/nav/LEVER-sK/,
# test runs runs/nav-test/LEVER-sK/{own,oracle}/; the tables go to reports/navigation/.
set -euo pipefail
cd "$(dirname "$0")/.."

declare -A SETTING=(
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
  local resume=()
  [ -f "$out/resume.pt" ] && resume=(--resume)
  ditaeval train --agent mjolnir-o --preset reduced-40k --seed "$seed" --set "${SETTING[$lever]}" \
    --out "$out" "${resume[@]}"
}

# The agent's own stop and the oracle stop on the 1000 test episodes, and their failures.
test_runs() {
  local name=$1 policy="runs/nav/$1/policy.safetensors" out="runs/nav-test/$1"
  ditaeval run --split test --agent mjolnir-o --policy "$policy" --out "$out/own" --resume
  ditaeval run --split test --agent mjolnir-o+oracle-stop --policy "$policy" --out "$out/oracle" --resume
  ditaeval failures "$out/oracle"
}

finished() {  # the arms whose every seed has a checkpoint, control first
  local arm seed ok
  for arm in control $LEVERS; do
    ok=1
    for seed in $SEEDS; do
      if [ "$arm" = control ]; then [ -f "runs/nav/control-s$seed/policy.safetensors" ] || ok=0
      else [ -f "runs/nav/$arm-s$seed/training.json" ] || ok=0; fi
    done
    [ "$ok" = 1 ] && echo "$arm"
  done
}

readout() {
  local arms arm seed methods_own=() methods_oracle=() runs
  arms=$(finished)
  case " $(echo $arms) " in *" control "*) ;; *) echo "no control yet: runs/nav/control-s{1,2}/" >&2; exit 2;; esac
  mkdir -p reports/navigation
  for arm in $arms; do
    for seed in $SEEDS; do test_runs "$arm-s$seed"; done
    runs=$(for seed in $SEEDS; do printf 'runs/nav-test/%s-s%s/own,' "$arm" "$seed"; done)
    runs=${runs%,}
    methods_own+=(--method "$arm=$runs")
    methods_oracle+=(--method "$arm=${runs//\/own/\/oracle}")
  done
  ditaeval table "${methods_own[@]}" --against control --out reports/navigation/screening-own.md
  ditaeval table "${methods_oracle[@]}" --against control --out reports/navigation/screening-oracle.md
  # shellcheck disable=SC2046  # one folder per arm and seed
  python scripts/navigation_table.py $(for arm in $arms; do for seed in $SEEDS; do
    printf '%s-s%s=runs/nav-test/%s-s%s ' "$arm" "$seed" "$arm" "$seed"; done; done) \
    > reports/navigation/screening.md
}

case "${1:-}" in
  train) train_lever "$2" "$3" ;;
  readout) readout ;;
  *) sed -n 2,12p "$0"; exit 2 ;;
esac
