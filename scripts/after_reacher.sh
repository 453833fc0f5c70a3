#!/usr/bin/env bash
# Chain run once the DDPG Reacher victim finishes training (this session's schedule; each step resumable).
set -euo pipefail
cd "$(dirname "$0")/.."
while pgrep -f "Reacher-v5 --algo ddpg " >/dev/null; do sleep 20; done
osrl-arena ship-victim --run runs/victims/ddpg-reacher-s0 --which best --name ddpg-reacher
nohup nice -n 5 python scripts/train_victim.py --task Reacher-v5 --algo sa-ddpg --timesteps 100000 --eval-every 10000 --eval-episodes 20 --run runs/victims/sa-ddpg-reacher-s0 > runs/logs/train_sa_ddpg_reacher.log 2>&1 &
osrl-arena train-dynamics --victim ddpg-reacher --kind all > runs/logs/dyn-ddpg-reacher.log 2>&1
bash scripts/run_experiments.sh attacks_reacher
