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


def one_line_exit_2(capsys, argv, *needles):
    """Run ``osrl-arena argv``: exit code 2 and one line on stderr holding every needle; returns that line."""
    from osrl_arena.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for needle in needles:
        assert needle in err, err
    return err
