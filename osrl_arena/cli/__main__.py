"""``python -m osrl_arena.cli``: the ``osrl-arena`` command."""

import sys

from osrl_arena.cli import main

sys.exit(main())
