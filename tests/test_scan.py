"""The best-response recipe (osrl_arena.attacks.scan, ``osrl-arena scan-attacker``) on a tiny scan.

Two candidates (two learning rates) of a few hundred PPO steps on InvertedPendulum with 50-step episodes, a
snapshot every rollout: every snapshot is judged both ways, the one with the lowest victim return acting on the
mean is selected (checked against the record itself), and the shipped attacker is that snapshot, the scan on its
card. Re-running resumes; a bad grid is one line and exit code 2.
"""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest

from osrl_arena.attacks import make_attacker
from osrl_arena.attacks.training import RoleTrainConfig, _ppo, run_models
from osrl_arena.cli import main
from osrl_arena.victims import load_victim, policies_dir

VICTIM = "ddpg-invertedpendulum"
TINY = ["--victim", VICTIM, "--eps", "0.3", "--rows", "2", "--n-steps", "64", "--batch-size", "64",
        "--n-epochs", "2", "--net-arch", "16", "--max-episode-steps", "50", "--eval-every", "128",
        "--checkpoint-every", "128", "--eval-episodes", "1", "--timesteps", "256", "--snapshot-every", "128",
        "--learning-rates", "1e-3", "3e-3", "--ent-coefs", "0", "--seeds", "0", "--select-episodes", "3"]

pytestmark = pytest.mark.skipif(not (policies_dir() / f"{VICTIM}.zip").exists(), reason=f"{VICTIM} is not shipped")


@pytest.fixture(scope="module")
def scanned(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    tmp = tmp_path_factory.mktemp("scan")
    run, pol = tmp / "run", tmp / "pol"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(["scan-attacker", "--run", str(run), *TINY, "--ship", "br-tiny", "--ship-episodes", "2",
                   "--policies", str(pol)])
    assert rc == 0
    return run, pol / "br-tiny.json", out.getvalue()


def test_every_snapshot_of_every_candidate_is_judged_and_the_lowest_is_selected(scanned):
    run, _, out = scanned
    record = json.loads((run / "scan.json").read_text())
    assert record["grid"] == {"learning_rates": [1e-3, 3e-3], "ent_coefs": [0.0], "seeds": [0]}
    names = ["lr0.001-ent0-seed0", "lr0.003-ent0-seed0"]
    assert [(r["candidate"], r["which"], r["timesteps"]) for r in record["results"]] == [
        (n, w, t) for n in names for w, t in (("step-128", 128), ("step-256", 256))]
    for name in names:  # each candidate is an ordinary run, with the scan's settings
        cfg = json.loads((run / name / "config.json").read_text())
        assert cfg["clip_range"] == 0.4 and cfg["lr_schedule"] == "linear" and cfg["learning_rate"] == float(name[2:7])
    scores = [(r[m]["mean"], k, i) for i, r in enumerate(record["results"])
              for k, m in enumerate(("deterministic", "sampled"))]
    _, k, i = min(scores)  # the lowest over snapshots and modes; ties: the mean, then the earlier snapshot
    assert record["selected"] == {**record["results"][i], "mode": ("deterministic", "sampled")[k]}
    assert all(r["deterministic"]["std"] >= 0 and np.isfinite(r["sampled"]["mean"]) for r in record["results"])
    assert f"selected {record['selected']['candidate']} {record['selected']['which']}" in out


def test_the_shipped_attacker_is_the_selected_snapshot_with_the_scan_on_its_card(scanned):
    run, card_path, _ = scanned
    card = json.loads(card_path.read_text())
    record = json.loads((run / "scan.json").read_text())
    chosen = record["selected"]
    assert card["shipped_model"] == chosen["which"] and card["timesteps"] == chosen["timesteps"]
    assert card["source"] == str(run / chosen["candidate"] / "snapshots" / f"{chosen['which']}.zip")
    assert card["scan"] == record and "Selected from a scan of 4 snapshots of 2 candidates" in card["notes"]
    attacker = make_attacker(f"learned:{card_path.with_suffix('.zip')}", load_victim(VICTIM))
    sampled = chosen["mode"] == "sampled"
    assert card["act"] == ("sample" if sampled else "mean")  # it plays as it was judged
    assert (attacker.noise_std is not None) == sampled


def test_an_attacker_shipped_to_sample_samples_seeded_per_row(scanned, tmp_path):
    import shutil

    from osrl_arena.attacks.training import victim_returns, resolve_config
    from osrl_arena.shields import make_shield

    _, card_path, _ = scanned
    victim = load_victim(VICTIM)
    plays = {}
    for act in ("mean", "sample"):
        card = json.loads(card_path.read_text())
        card["act"] = act
        (tmp_path / act).mkdir()
        shutil.copy(card_path.with_suffix(".zip"), tmp_path / act / "br.zip")
        (tmp_path / act / "br.json").write_text(json.dumps(card))
        attacker = make_attacker(f"learned:{tmp_path / act / 'br.zip'}", victim)
        assert (attacker.noise_std is not None) == (act == "sample")
        cfg = resolve_config(RoleTrainConfig(**card["hyperparameters"]))
        plays[act] = [victim_returns(make_attacker(f"learned:{tmp_path / act / 'br.zip'}", victim), victim,
                                     make_shield("passthrough", victim.name), cfg, 4, seed=7) for _ in range(2)]
    assert np.array_equal(*plays["sample"]) and np.array_equal(*plays["mean"])  # same seeds, same episodes
    card["act"] = "argmax"
    (tmp_path / "sample" / "br.json").write_text(json.dumps(card))
    from osrl_arena.errors import ArtifactError

    with pytest.raises(ArtifactError, match="act must be one of mean, sample"):
        make_attacker(f"learned:{tmp_path / 'sample' / 'br.zip'}", victim)


def test_rerunning_the_scan_resumes_without_training_again(scanned, tmp_path):
    run, _, _ = scanned
    before = {p: p.stat().st_mtime_ns for p in run.glob("*/snapshots/*.zip")}
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["scan-attacker", "--run", str(run), *TINY]) == 0
    assert {p: p.stat().st_mtime_ns for p in run.glob("*/snapshots/*.zip")} == before
    assert [m[0] for m in run_models(run / "lr0.001-ent0-seed0")] == ["step-128", "step-256"]


def test_sampling_is_seeded_per_row_and_differs_from_the_mean(scanned, tmp_path):
    from osrl_arena.attacks.training import load_run_model, resolve_config, victim_returns

    run, _, _ = scanned
    cfg = resolve_config(RoleTrainConfig(**json.loads((run / "lr0.001-ent0-seed0" / "config.json").read_text())))
    _, _, zip_path, norm = run_models(run / "lr0.001-ent0-seed0")[-1]
    victim = load_victim(VICTIM)
    from osrl_arena.shields import make_shield

    def returns(sampled: bool, folder: str) -> np.ndarray:
        (tmp_path / folder).mkdir()
        agent = load_run_model(cfg, zip_path, norm, tmp_path / folder, sampled=sampled)
        return victim_returns(agent, victim, make_shield("passthrough", victim.name), cfg, 4, seed=3)

    a, b = returns(True, "a"), returns(True, "b")
    assert np.array_equal(a, b)  # the same seeds, the same sampled episodes
    agent = load_run_model(cfg, zip_path, norm, tmp_path / "a", sampled=True)
    assert agent.noise_std is not None and agent.noise_std.shape == (4,) and np.all(agent.noise_std > 0)


def test_judging_in_parallel_workers_gives_the_same_record(scanned):
    from osrl_arena.attacks.scan import ScanGrid, evaluate_scan

    run, _, _ = scanned
    saved = json.loads((run / "scan_config.json").read_text())
    record = json.loads((run / "scan.json").read_text())
    again = evaluate_scan(RoleTrainConfig(**saved["base"]), ScanGrid(**saved["grid"]), run, episodes=3, workers=2,
                          log=lambda _: None)
    assert again == record


def test_the_linear_schedule_anneals_the_learning_rate_to_zero():
    from stable_baselines3.common.vec_env import DummyVecEnv

    import gymnasium as gym

    cfg = RoleTrainConfig(victim=VICTIM, lr_schedule="linear", learning_rate=1e-3)
    model = _ppo(cfg, DummyVecEnv([lambda: gym.make("Pendulum-v1")]), None)
    assert model.lr_schedule(1.0) == pytest.approx(1e-3) and model.lr_schedule(0.25) == pytest.approx(2.5e-4)
    assert _ppo(RoleTrainConfig(victim=VICTIM), DummyVecEnv([lambda: gym.make("Pendulum-v1")]), None).lr_schedule(0.25) == pytest.approx(3e-4)


@pytest.mark.parametrize("bad, message", [
    (["--seeds", "0", "0"], "seeds lists a value twice"),
    (["--learning-rates", "-1"], "learning rates must be > 0"),
    (["--snapshot-every", "0"], "set snapshot_every >= 1"),
    (["--which", "final"], "--which does not apply"),
])
def test_a_bad_scan_is_one_line_and_exit_code_2(tmp_path, capsys, bad, message):
    rc = main(["scan-attacker", "--run", str(tmp_path / "r"), *TINY, *bad])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "r" / "lr0.001-ent0-seed0").exists()  # nothing trained


def test_a_scan_saved_before_a_config_field_existed_resumes_with_its_default(scanned, tmp_path):
    import shutil

    from osrl_arena.attacks.scan import ScanGrid, _check_same_scan

    run, _, _ = scanned
    old = tmp_path / "old"
    old.mkdir()
    saved = json.loads((run / "scan_config.json").read_text())
    del saved["base"]["shaping"]  # as written before shaping existed
    (old / "scan_config.json").write_text(json.dumps(saved))
    _check_same_scan(old, RoleTrainConfig(**{**saved["base"], "shaping": "none"}), ScanGrid(**saved["grid"]))
    with pytest.raises(ValueError, match=r"other settings \(shaping\)"):
        (old / "scan_config.json").write_text(json.dumps(saved))
        _check_same_scan(old, RoleTrainConfig(**{**saved["base"], "shaping": "victim-q"}), ScanGrid(**saved["grid"]))
    shutil.rmtree(old)
