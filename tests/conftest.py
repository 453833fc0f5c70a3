import os

import pytest

# Offscreen MuJoCo rendering without a display (osmesa is not installed on these machines).
os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

torch.set_num_threads(1)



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
