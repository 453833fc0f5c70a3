import os
from pathlib import Path

import pytest

# Offscreen MuJoCo rendering without a display (osmesa is not installed on these machines).
os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

torch.set_num_threads(1)

#: The reference material beside the repository (the paper, SA_DDPG's release): ``../shared`` from its root.
SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture
def shared():
    """``shared(relative) -> Path`` of ``../shared/relative``. Where it is missing the test skips, naming the
    path; under ``CI=true`` (where ``../shared`` is provided) it fails instead, naming the path: a missing
    reference file is then an error, not a silent skip. ``root`` replaces ``../shared`` (tests of this)."""

    def need(relative: str, root: Path | None = None) -> Path:
        path = (SHARED if root is None else Path(root)) / relative
        if path.exists():
            return path
        if os.environ.get("CI", "").strip().lower() == "true":
            pytest.fail(f"reference file ../shared/{relative} is missing ({path}); CI=true, where ../shared must "
                        "hold it beside the repository: provide it, or run without CI=true to skip", pytrace=False)
        pytest.skip(f"../shared/{relative} is not beside the repository ({path})")

    return need



@pytest.fixture
def alone_and_batched():
    """``play(agents, victim, seeds, **arena_kwargs) -> (alone, batched)``: each seed's episode played alone
    through the AEC env and all of them in lockstep through ``play_batch``, every play with a fresh
    ``(attacker, shield) = agents()`` (the shields keep per-row memory)."""
    from osrl_arena import play_episode
    from osrl_arena.env.batch import play_batch

    def play(agents, victim, seeds, **kw):
        alone = [play_episode(*agents(), victim, seed=s, **kw) for s in seeds]
        return alone, play_batch(*agents(), victim, list(seeds), **kw)

    return play
