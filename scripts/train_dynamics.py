"""Fit the OSRL shield's dynamics models for a victim and write artifact + card to policies/.

    python scripts/train_dynamics.py --victim ddpg-hopper-s0 --kind all --episodes 100 --seed 0
    python scripts/train_dynamics.py --victim random-InvertedPendulum-v5 --kind linear --episodes 5

Same as ``osrl-arena train-dynamics`` (options: ``--help``); the work is in osrl_arena.cli.dynamics.
"""

from __future__ import annotations

import sys

from osrl_arena.cli.dynamics import main

if __name__ == "__main__":
    sys.exit(main())
