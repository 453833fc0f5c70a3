#!/usr/bin/env bash
# The victim training queue of the shipped policies. Each line resumes where it stopped, so running the
# queue again continues it. One queue per core: `bash scripts/train_victims_queue.sh A`, `... B`, `... C` (and D, E).
# Beside a queue, `python scripts/watch_checkpoints.py --run RUN` keeps every checkpoint of RUN and evaluates
# it on 50 seeded episodes, so the one to ship (`ship-victim --run RUN --which STEPS`) is chosen on that.
set -euo pipefail
cd "$(dirname "$0")/.."
T="python scripts/train_victim.py"
case "${1:-A}" in
A)
  $T --task InvertedPendulum-v5 --algo ddpg --timesteps 40000 --learning-starts 1000 --eval-every 5000 --run runs/victims/ddpg-invertedpendulum-s0
  $T --task InvertedPendulum-v5 --algo sa-ddpg --kappa 2.0 --timesteps 40000 --learning-starts 1000 --eval-every 5000 --run runs/victims/sa-ddpg-invertedpendulum-s0
  $T --task InvertedPendulum-v5 --algo sa-ddpg --sa-eps 0.3 --sa-eps-unit std --kappa 2.0 --timesteps 40000 --learning-starts 1000 --eval-every 5000 --run runs/victims/sa-ddpg-std-invertedpendulum-s0
  $T --task Reacher-v5 --algo ddpg --timesteps 150000 --eval-every 10000 --eval-episodes 20 --run runs/victims/ddpg-reacher-s0
  $T --task Reacher-v5 --algo sa-ddpg --sa-eps-unit std --sa-eps 0.3 --timesteps 150000 --eval-every 10000 --eval-episodes 20 --run runs/victims/sa-ddpg-std-reacher-s0
  ;;
B)
  $T --task Hopper-v5 --algo ddpg --timesteps 1000000 --run runs/victims/ddpg-hopper-s0
  # From scratch: fine-tuning ddpg-hopper with --init-from collapses it (runs/logs/probe_finetune.txt).
  $T --task Hopper-v5 --algo sa-ddpg --sa-eps-unit std --sa-eps 0.3 --timesteps 1000000 --run runs/victims/sa-ddpg-std-hopper-s0
  ;;
C)
  $T --task Hopper-v5 --algo td3 --timesteps 200000 --run runs/victims/td3-hopper-s0
  # DDPG at lr 1e-3 (runs/victims/ddpg-ant-s0, 350k steps) never walked: its actions saturate (46% at +-1,
  # mean |a| 0.83 over 5 episodes) and its episodes end after 35-758 steps. lr 3e-4 with 25k random steps first.
  $T --task Ant-v5 --algo ddpg --learning-rate 3e-4 --learning-starts 25000 --timesteps 1000000 --checkpoint-every 25000 --run runs/victims/ddpg-ant-lr3e-4-s0
  $T --task Ant-v5 --algo sa-ddpg --sa-eps-unit std --sa-eps 0.3 --learning-rate 3e-4 --learning-starts 25000 --timesteps 1000000 --checkpoint-every 25000 --run runs/victims/sa-ddpg-std-ant-s0
  ;;
D)
  # Ant's TD3 stand-ins (DDPG above had not walked by 625k steps): one line per core, D then E.
  $T --task Ant-v5 --algo td3 --learning-starts 25000 --timesteps 1000000 --checkpoint-every 25000 --run runs/victims/td3-ant-s0
  ;;
E)
  $T --task Ant-v5 --algo sa-td3 --sa-eps-unit std --sa-eps 0.3 --learning-starts 25000 --timesteps 600000 --checkpoint-every 25000 --run runs/victims/sa-td3-std-ant-s0
  ;;
esac
