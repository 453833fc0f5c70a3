#!/usr/bin/env bash
# Ship the DDPG Hopper victim at its best evaluation so far (training goes on), fit its shield's dynamics
# models, then run the Hopper experiments. This session's schedule; each step is resumable.
set -euo pipefail
cd "$(dirname "$0")/.."
osrl-arena ship-victim --run runs/victims/ddpg-hopper-s0 --which best --name ddpg-hopper \
  --notes "Shipped from the best 5-episode evaluation of a run still in progress (target >= 3000 not reached on this compute; see progress.csv)"
osrl-arena train-dynamics --victim ddpg-hopper --kind linear > runs/logs/dyn-ddpg-hopper.log 2>&1
osrl-arena train-dynamics --victim ddpg-hopper --kind mlp >> runs/logs/dyn-ddpg-hopper.log 2>&1
bash scripts/run_experiments.sh attacks_hopper
