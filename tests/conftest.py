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


# ------------------------------------------------------------------ card replays, keyed by numerics

#: Replays of shipped cards' episodes recorded under other numerics than the cards' own (see check_replay).
REPLAYS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "replays.json")


def _fingerprint() -> str:
    from osrl_arena.rows import numerics_fingerprint

    return numerics_fingerprint()


def _card_numerics(card: str) -> str | None:
    """The ``numerics`` a shipped card records (None for a card made before cards recorded it, or no card)."""
    import json

    from osrl_arena.victims import policies_dir

    path = policies_dir() / f"{card}.json"
    try:
        return json.loads(path.read_text()).get("numerics")
    except (OSError, ValueError):
        return None


@pytest.fixture(scope="session")
def check_replay():
    """``check(card_name, seed, got, carded)``: a shipped card's episode, played again here, returns what was
    recorded for it.

    A card's figures were measured on the machine that made it; a chaotic task turns another CPU's last bits
    into another episode (a sign of a gradient flips, a hopper falls a step sooner). So the expected return is
    the one ``tests/data/replays.json`` records for this process's :func:`osrl_arena.rows.numerics_fingerprint`
    when it records one, else the card's own (the numerics it was made with). A card that names its numerics
    (``numerics``, written by ``ship_role``) and was made under others than this process's, with no replay recorded
    for this one, is skipped, saying so: no figure from here is known to check it against. ``OSRL_RECORD_REPLAYS=1`` records
    what this machine gives instead of checking (run with ``-n 0``:
    ``OSRL_RECORD_REPLAYS=1 python -m pytest -n 0 -k shipped``), to be committed with the fingerprint it names.
    """
    import json
    import math

    fp = _fingerprint()
    table = json.load(open(REPLAYS)) if os.path.exists(REPLAYS) else {}
    record = os.environ.get("OSRL_RECORD_REPLAYS") == "1"

    def check(card: str, seed: int, got: float, carded: float) -> None:
        if record:
            table.setdefault(fp, {})[card] = {"seed": int(seed), "return": float(got), "carded": float(carded)}
            with open(REPLAYS, "w") as f:
                json.dump(dict(sorted(table.items())), f, indent=1, sort_keys=True)
                f.write("\n")
            return
        entry = table.get(fp, {}).get(card)
        made_under = _card_numerics(card)
        if entry is None and made_under is not None and made_under != fp:
            pytest.skip(f"{card}: its card was measured under numerics {made_under}, and tests/data/replays.json records "
                        f"no replay for this machine's ({fp}); record one with OSRL_RECORD_REPLAYS=1 python -m pytest "
                        "-n 0 -k shipped")
        want = carded if entry is None else entry["return"]
        if entry is not None:
            assert entry["seed"] == seed and entry["carded"] == carded, (
                f"{card}: tests/data/replays.json records seed {entry['seed']} / card figure {entry['carded']}, the "
                f"card now says seed {seed} / {carded}: record the replay again"
            )
        assert math.isclose(got, want, rel_tol=1e-6), (
            f"{card}: episode seed {seed} returned {got!r}, expected {want!r} "
            + ("(tests/data/replays.json, this machine's numerics " if entry is not None else "(the card's figure; ")
            + f"numerics fingerprint {fp}"
            + (")" if entry is not None else ": none recorded for it in tests/data/replays.json. If the card was made "
               "on another machine, record this one's with OSRL_RECORD_REPLAYS=1 python -m pytest -n 0 -k shipped)")
        )

    return check


def one_line_exit_2(capsys, argv, *needles):
    """Run ``osrl-arena argv``: exit code 2 and one line on stderr holding every needle; returns that line."""
    from osrl_arena.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for needle in needles:
        assert needle in err, err
    return err
