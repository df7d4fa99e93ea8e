#!/usr/bin/env bash
# Regenerate reports/ from the shipped checkpoints (the figures quoted in README.md and reports/README.md).
# Runs go to runs/ (not committed); the markdown, CSV and figures are copied to reports/.
set -euo pipefail
cd "$(dirname "$0")/.."
baselines="tdvn scene-prior savn mjolnir-r"
# Not in the paper: the paper agents trained with the navigation lever that passed its
# screening (reports/navigation/).
levers="mjolnir-o+horizon dita+horizon mjolnir-o+horizon+oracle-stop"
for agent in random oracle mjolnir-o mjolnir-o+oracle-stop dita servo $baselines $levers; do
  ditaeval run --split test --agent "$agent" --out "runs/$agent-test-s0" --resume
done
for agent in $baselines; do
  ditaeval report "runs/$agent-test-s0" --out "reports/$agent-test"
done
# Table 1: every method, the hand-coded reference and the oracle bounds, each paired against
# DITA; and against random (each baseline must beat it).
table_runs=""
for agent in random tdvn scene-prior savn mjolnir-r mjolnir-o dita mjolnir-o+horizon dita+horizon servo \
    mjolnir-o+oracle-stop mjolnir-o+horizon+oracle-stop oracle; do
  table_runs="$table_runs runs/$agent-test-s0"
done
ditaeval table $table_runs --against runs/dita-test-s0 --out reports/table1.md
ditaeval table $table_runs --against runs/random-test-s0 --out reports/table1-vs-random.md
# The paper's ordering TD-VN ~ Scene Prior ~ SAVN < MJOLNIR-r < MJOLNIR-o < DITA: the learned
# methods paired against each of them in turn.
learned=""
for agent in tdvn scene-prior savn mjolnir-r mjolnir-o dita; do
  learned="$learned runs/$agent-test-s0"
done
for agent in tdvn scene-prior savn mjolnir-r mjolnir-o; do
  ditaeval table $learned --against "runs/$agent-test-s0" --out "reports/ordering/against-$agent.md"
done
ditaeval report runs/dita-test-s0 --out reports/dita-test
ditaeval report runs/mjolnir-o-test-s0 --out reports/mjolnir-o-test
ditaeval report runs/mjolnir-o+oracle-stop-test-s0 --out reports/mjolnir-o+oracle-stop-test
ditaeval report runs/random-test-s0 --out reports/random-test
ditaeval report runs/servo-test-s0 --out reports/servo-test
for agent in $levers; do
  ditaeval report "runs/$agent-test-s0" --out "reports/$agent-test"
done
ditaeval compare runs/mjolnir-o-test-s0 runs/dita-test-s0 --out reports/compare-dita-vs-mjolnir-o.md
ditaeval compare runs/dita-test-s0 runs/servo-test-s0 --out reports/compare-servo-vs-dita.md
# With the oracle stop, what is left is navigation: why those episodes fail.
for agent in dita mjolnir-o mjolnir-o+oracle-stop $baselines $levers; do
  ditaeval failures "runs/$agent-test-s0"
  mkdir -p "reports/failures/$agent"
  cp runs/$agent-test-s0/failure* runs/$agent-test-s0/action_mix.csv "reports/failures/$agent/"
done
ditaeval ablate threshold --per-scene "${ABLATE_PER_SCENE:-10}" --out runs/ablate-threshold
ditaeval ablate box --per-scene "${ABLATE_PER_SCENE:-10}" --out runs/ablate-box
ditaeval ablate box --agent dita --per-scene "${ABLATE_PER_SCENE:-10}" --out runs/ablate-box-dita
# The retrained judges read their inputs and learn as the shipped judge did (its config's
# area_scale and box_geometry, its training's judge learning rate).
judge_reading=$(python -c "from ditaeval.agents.checkpoints import load_judge; \
j = load_judge('checkpoints/dita/judge.safetensors'); c = j.model.config; \
print('--area-scale', c.area_scale, '--box-geometry' if c.box_geometry else '--no-box-geometry', \
'--learning-rate', j.metadata['training']['config']['judge_learning_rate'])")
# shellcheck disable=SC2086  # several options, split on purpose
ditaeval ablate gamma $judge_reading --per-scene "${ABLATE_PER_SCENE:-10}" --out runs/ablate-gamma
ditaeval ablate judge --per-scene "${ABLATE_PER_SCENE:-10}" --out runs/ablate-judge --resume
# The judge against the gate on all 1000 test episodes (the acceptance test of the judge).
ditaeval ablate judge --per-scene 25 --out runs/ablate-judge-1000 --resume
for name in threshold box box-dita gamma judge judge-1000; do
  mkdir -p "reports/ablations/$name"
  find "runs/ablate-$name" -maxdepth 1 -type f \( -name '*.md' -o -name '*.csv' -o -name '*.png' \) \
    -exec cp {} "reports/ablations/$name/" \;
done
# Over training seeds: the shipped checkpoint is seed 0, checkpoints/seeds/ holds the others.
scripts/seed_reports.sh
