#!/usr/bin/env bash
# The experiments behind the figures in the README and the closing notes; each is a resumable tournament
# whose leaderboard is written to runs/logs/<name>.txt (the .db files are not committed: re-run to get them).
set -euo pipefail
cd "$(dirname "$0")/.."
for name in "$@"; do
  osrl-arena tournament "scripts/configs/$name.toml" --db "runs/$name.db" --workers "${WORKERS:-1}" --no-progress
  osrl-arena leaderboard --db "runs/$name.db" > "runs/logs/$name.txt"
done
