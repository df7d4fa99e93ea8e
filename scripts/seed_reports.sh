#!/usr/bin/env bash
# The reports over training seeds (reports/seeds/): every seed's test run, DITA's termination
# decomposition per seed and over seeds, Table 1's method rows, DITA against MJOLNIR-o over
# seeds, every seed's validation curve, and how each seed was trained (trainings.md).
#
#   scripts/seed_reports.sh            (scripts/make_reports.sh runs it)
#
# Seed 0 of an agent is its shipped checkpoint, checkpoints/<agent>/; seed k >= 1 is the kept
# folder checkpoints/seeds/<agent>/seed-<k>/ of `ditaeval train --agent <agent> --preset reduced
# --seed <k>` (policy, DITA's judge, training.json, logs/). The baselines have one seed.
# SEED_PER_SCENE (default 25: the 1000 test episodes), SEEDS_DIR, RUNS_DIR and REPORTS_DIR
# (defaults checkpoints/seeds, runs, reports/seeds) choose the episodes and the folders.
set -euo pipefail
cd "$(dirname "$0")/.."
per_scene=${SEED_PER_SCENE:-25}
seeds_dir=${SEEDS_DIR:-checkpoints/seeds}
runs=${RUNS_DIR:-runs}
reports=${REPORTS_DIR:-reports/seeds}
baselines="tdvn scene-prior savn mjolnir-r"
declare -A LABEL=([dita]=DITA [mjolnir-o]=MJOLNIR-o [tdvn]=TD-VN [scene-prior]="Scene-Prior"
                  [savn]=SAVN [mjolnir-r]=MJOLNIR-r)

training_folders() {  # AGENT: its training folders, seed 0 first, one per line
  echo "checkpoints/$1"
  find "$seeds_dir/$1" -mindepth 1 -maxdepth 1 -name 'seed-*' -type d 2>/dev/null | sort -V  # seed-2 before seed-10
}

seed_of() {  # FOLDER: 0 for checkpoints/<agent>, k for .../seed-<k>
  case "$1" in *seed-*) echo "${1##*seed-}" ;; *) echo 0 ;; esac
}

test_run() {  # AGENT FOLDER: its test run (reused when finished), printed
  local agent=$1 folder=$2 out judge=()
  out="$runs/$agent-test-s$(seed_of "$folder")"
  [ "$agent" = dita ] && judge=(--judge "$folder/judge.safetensors")
  ditaeval run --split test --agent "$agent" --policy "$folder/policy.safetensors" "${judge[@]}" \
    --per-scene "$per_scene" --out "$out" --resume < /dev/null > /dev/null
  echo "$out"
}

mkdir -p "$reports"
methods=() curves=() dita_runs="" mjolnir_runs="" judge_ablations=()
for agent in dita mjolnir-o; do
  runs_of_agent="" folders=""
  while read -r folder; do
    runs_of_agent="$runs_of_agent,$(test_run "$agent" "$folder")"
    folders="$folders,$folder"
  done < <(training_folders "$agent")
  methods+=(--method "${LABEL[$agent]}=${runs_of_agent#,}")
  curves+=("${LABEL[$agent]}=${folders#,}")
  [ "$agent" = dita ] && dita_runs=${runs_of_agent#,} || mjolnir_runs=${runs_of_agent#,}
done
for agent in $baselines; do
  methods+=(--method "${LABEL[$agent]}=$(test_run "$agent" "checkpoints/$agent")")
done

# DITA's termination decomposition on the same episodes, per seed, then over seeds.
while read -r folder; do
  out="$runs/ablate-judge-1000-s$(seed_of "$folder")"
  ditaeval ablate judge --policy "$folder/policy.safetensors" --judge "$folder/judge.safetensors" \
    --per-scene "$per_scene" --out "$out" --resume < /dev/null > /dev/null
  judge_ablations+=("$out")
  if [ "$(seed_of "$folder")" != 0 ]; then  # seed 0's is in reports/ablations/judge-1000/
    mkdir -p "$reports/$(basename "$out")"
    find "$out" -maxdepth 1 -type f \( -name '*.md' -o -name '*.csv' -o -name '*.png' \) \
      -exec cp {} "$reports/$(basename "$out")/" \;
  fi
done < <(training_folders dita)
ditaeval ablate summary "${judge_ablations[@]}" --out "$reports" > /dev/null

ditaeval table "${methods[@]}" --against DITA --out "$reports/table1-methods.md" > /dev/null
ditaeval compare --method "MJOLNIR-o=$mjolnir_runs" --method "DITA=$dita_runs" \
  --out "$reports/compare-dita-vs-mjolnir-o.md" > /dev/null
python scripts/plot_seeds.py "$reports/val_sr_seeds.png" "${curves[@]}"
# shellcheck disable=SC2046  # one folder per line
python scripts/seed_trainings.py $(training_folders dita) $(training_folders mjolnir-o) > "$reports/trainings.md"
for run in ${dita_runs//,/ } ${mjolnir_runs//,/ }; do  # seed 0's are reports/<agent>-test/
  case "$run" in *-s0) ;; *) ditaeval report "$run" --out "$reports/$(basename "$run")" > /dev/null ;; esac
done
