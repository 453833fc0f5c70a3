"""The PPO family's released agents (WocaR-PPO): the safe importer, the victims, the recurrent (LSTM) victim."""

from __future__ import annotations

import builtins
import io
import json
import os
import shutil
import subprocess
import sys
import types
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import one_line_exit_2
from osrl_arena import NoAttack, Passthrough, UniformNoise, play_episode
from osrl_arena.artifacts import policies_dir
from osrl_arena.cli import main
from osrl_arena.errors import ArtifactError, ConfigError
from osrl_arena.victims import load_victim
from osrl_arena.victims.ppo_family import RecurrentPPOVictim, import_ppo_victim, is_ppo_family, read_agent

VICTIMS = {  # name -> (task, policy, has worst-case Q)
    "liang2022-wocar-ppo-hopper": ("Hopper-v5", "mlp", True),
    "liang2022-wocar-ppo-walker2d": ("Walker2d-v5", "mlp", True),
    "liang2022-wocar-ppo-halfcheetah": ("HalfCheetah-v5", "lstm", False),
    "liang2022-wocar-ppo-mlp-halfcheetah": ("HalfCheetah-v5", "mlp", True),
    "liang2022-wocar-ppo-ant": ("sa_ddpg/Ant-v5", "lstm", False),
}
HOPPER = policies_dir() / "liang2022-wocar-ppo-hopper.model"


# ------------------------------------------------------------------------------------------- the shipped files


@pytest.mark.parametrize("name", list(VICTIMS))
def test_the_shipped_agents_load_as_victims_with_their_cards(name):
    task, policy, has_q = VICTIMS[name]
    victim = load_victim(name)
    card = victim.card
    assert (card["task"], card["policy"], card["artifact"], victim.task) == (task, policy, "ppo-family", task)
    assert card["origin"]["repository"] == "umd-huang-lab/WocaR-RL" and card["origin"]["license_file"] == "LICENSE-WocaR-RL"
    assert "MIT License" in (policies_dir() / "LICENSE-WocaR-RL").read_text()
    assert card["obs_scale"] == card["obs_normalizer"]["std"] and card["obs_normalizer"]["frozen"] is True
    assert card["natural_return"]["episodes"] == 50 and len(card["obs_scale"]) == victim.obs_dim
    assert isinstance(victim, RecurrentPPOVictim) == (policy == "lstm")
    assert (getattr(victim, "critic", None) is not None) == has_q
    rng = np.random.default_rng(0)
    x = np.asarray(card["obs_normalizer"]["mean"]) + 3 * rng.normal(size=(16, victim.obs_dim)) * np.asarray(card["obs_scale"])
    victim.reset(list(range(16)))
    a = victim.act(x)
    assert a.shape == (16, victim.act_dim) and np.all(a >= victim.act_low) and np.all(a <= victim.act_high)


def test_the_recogniser_reads_content_not_names(tmp_path):
    raw = HOPPER.read_bytes()
    assert is_ppo_family(raw)
    sa_ddpg = policies_dir() / "zhang2020-ddpg-hopper.model"
    assert not is_ppo_family(sa_ddpg.read_bytes())  # a plain state dict: SA_DDPG's path
    agent = read_agent(raw, HOPPER)
    assert {"policy_model", "val_model", "q_model", "envs"} <= set(agent)


# ------------------------------------------------------------------------------------------ hostile input


def _hostile_file(path: Path, monkeypatch: pytest.MonkeyPatch, call: object, args: tuple, zip_format: bool = False) -> Path:
    """A legacy torch file of the family's shape (a policy_gradients Env among tensors) that names ``call``: a
    plain unpickler would call ``call(*args)``."""

    class Evil:
        def __reduce__(self):
            return call, args

    class Env:  # pickled as policy_gradients.custom_env.Env, as the released files are
        pass

    package, module = types.ModuleType("policy_gradients"), types.ModuleType("policy_gradients.custom_env")
    Env.__module__, Env.__qualname__ = "policy_gradients.custom_env", "Env"
    module.Env = Env
    monkeypatch.setitem(sys.modules, "policy_gradients", package)
    monkeypatch.setitem(sys.modules, "policy_gradients.custom_env", module)
    state = OrderedDict(w=torch.zeros(2, 2))
    # The hook first: a plain unpickler runs it before it needs any module of the original code.
    torch.save({"hook": Evil(), "policy_model": state, "val_model": state, "envs": [Env()]}, path,
               _use_new_zipfile_serialization=zip_format)
    return path


# Named as the file names them: torch.save's pickle protocol 2 writes Python 2 names (__builtin__.exec,
# commands.check_call) that torch's unpickler maps back (exec) or not.
@pytest.mark.parametrize("call, named", [(os.system, "posix.system"), (builtins.exec, "exec"),
                                         (subprocess.check_call, "commands.check_call")])
@pytest.mark.parametrize("zip_format", [False, True], ids=["legacy", "zip"])
def test_a_file_naming_any_callable_is_refused_and_runs_nothing(tmp_path, monkeypatch, capsys, call, named, zip_format):
    marker = tmp_path / "ran"
    argument = f"import pathlib; pathlib.Path({str(marker)!r}).touch()" if call is builtins.exec else f"touch {marker}"
    args = (["touch", str(marker)],) if call is subprocess.check_call else (argument,)
    hostile = _hostile_file(tmp_path / "hostile.model", monkeypatch, call, args, zip_format)
    monkeypatch.delitem(sys.modules, "policy_gradients.custom_env")  # the loader must not need the original code
    assert is_ppo_family(hostile.read_bytes())
    out = tmp_path / "policies"
    rc = main(["import-victim", str(hostile), "--task", "Hopper-v5", "--name", "x", "--policies", str(out)])
    assert not marker.exists(), "the pickled call ran"
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert f"refused global {named}" in err and "nothing was loaded or written" in err, err
    with pytest.raises(ArtifactError, match=f"refused global {named}"):
        read_agent(hostile.read_bytes(), hostile)
    assert not marker.exists() and not out.exists()


def test_an_unknown_class_of_the_original_code_is_refused_by_name(tmp_path):
    raw = HOPPER.read_bytes()
    bad = raw.replace(b"cpolicy_gradients.torch_utils\nIdentity\n", b"cpolicy_gradients.torch_utils\nIdentitz\n", 1)
    assert bad != raw
    with pytest.raises(ArtifactError, match="refused global policy_gradients.torch_utils.Identitz"):
        read_agent(bad, tmp_path / "x.model")


def test_an_object_array_is_refused_by_its_type(tmp_path):
    blob = io.BytesIO()
    torch.save({"policy_model": {}, "val_model": {}, "envs": [np.array([print], dtype=object)]}, blob,
               _use_new_zipfile_serialization=False)
    with pytest.raises(ArtifactError, match="refused (to rebuild a numpy.dtypes.ObjectDType|global builtins.print)"):
        read_agent(blob.getvalue(), tmp_path / "x.model")


def test_a_released_file_without_card_loads_only_when_trusted(tmp_path):
    bare = tmp_path / "wocar_hopper.model"
    shutil.copy(HOPPER, bare)
    with pytest.raises(ArtifactError, match="has no card"):
        load_victim(bare, task="Hopper-v5")
    victim, shipped = load_victim(bare, task="Hopper-v5", trust=True), load_victim("liang2022-wocar-ppo-hopper")
    x = np.asarray(shipped.card["obs_normalizer"]["mean"])[None] + 0.1
    np.testing.assert_array_equal(victim.act(x), shipped.act(x))


def test_truncated_file_is_refused_and_nothing_is_written(tmp_path, capsys):
    raw = HOPPER.read_bytes()
    cut = tmp_path / "cut.model"
    cut.write_bytes(raw[: len(raw) // 2])
    out = tmp_path / "policies"
    one_line_exit_2(capsys, ["import-victim", str(cut), "--task", "Hopper-v5", "--name", "x", "--policies", str(out)],
                     "truncated or corrupt")
    assert not out.exists()


def test_tampered_copy_is_refused_against_its_card(tmp_path, monkeypatch, capsys):
    folder = tmp_path / "policies"
    folder.mkdir()
    for suffix in (".model", ".json"):
        shutil.copy(HOPPER.with_suffix(suffix), folder / f"liang2022-wocar-ppo-hopper{suffix}")
    raw = bytearray(HOPPER.read_bytes())
    raw[-100] ^= 0x40  # a weight's byte: still readable, other numbers
    (folder / "liang2022-wocar-ppo-hopper.model").write_bytes(bytes(raw))
    monkeypatch.setenv("OSRL_ARENA_POLICIES", str(folder))
    with pytest.raises(ArtifactError, match="was modified, truncated or replaced"):
        load_victim("liang2022-wocar-ppo-hopper")
    one_line_exit_2(capsys, ["evaluate-victim", "liang2022-wocar-ppo-hopper", "--episodes", "1"], "sha256")


@pytest.mark.parametrize("task, needle", [("Walker2d-v5", "task Walker2d-v5 has observations (17,)"),
                                          ("Ant-v5", "it fits sa_ddpg/Ant-v5")])
def test_wrong_task_is_refused_in_one_line(tmp_path, capsys, task, needle):
    source = HOPPER if task == "Walker2d-v5" else policies_dir() / "liang2022-wocar-ppo-ant.model"
    out = tmp_path / "policies"
    one_line_exit_2(capsys, ["import-victim", str(source), "--task", task, "--name", "x", "--policies", str(out)], needle)
    assert not out.exists()


def test_sa_ddpg_flags_are_refused_for_this_format_and_needed_for_the_other(tmp_path, capsys):
    one_line_exit_2(capsys, ["import-victim", str(HOPPER), "--task", "Hopper-v5", "--name", "x", "--kind", "vanilla",
                              "--policies", str(tmp_path)], "PPO-family agent: --kind and --sarsa are for SA_DDPG")
    sa = policies_dir() / "zhang2020-ddpg-hopper.model"
    one_line_exit_2(capsys, ["import-victim", str(sa), "--task", "Hopper-v5", "--name", "x", "--policies", str(tmp_path)],
                     "needs --config and --kind")


def test_import_copies_the_bytes_and_writes_a_card(tmp_path):
    card_path = import_ppo_victim(HOPPER, "w-hopper", "Hopper-v5", episodes=1, policies=tmp_path,
                                  origin={"repository": "umd-huang-lab/WocaR-RL"})
    card = json.loads(card_path.read_text())
    assert card_path.with_suffix(".model").read_bytes() == HOPPER.read_bytes()
    shipped = json.loads(HOPPER.with_suffix(".json").read_text())
    assert card["sha256"] == shipped["sha256"] == shipped["origin"]["sha256"]
    assert card["natural_return"]["returns"][0] == pytest.approx(shipped["natural_return"]["returns"][0], rel=1e-6)
    with pytest.raises(ArtifactError, match="already shipped"):
        import_ppo_victim(HOPPER, "w-hopper", "Hopper-v5", episodes=1, policies=tmp_path)


# ------------------------------------------------------------------------- the released network, independently


def _independent_hopper() -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """The released Hopper agent's policy tensors and ZFilter, read without osrl_arena: torch's weights-only
    unpickler with this test's own inert classes (float64 numpy from here on)."""
    from numpy._core import multiarray

    class Inert:
        def __setstate__(self, state):
            self.state = state

    names = ["policy_gradients.custom_env.Env", "policy_gradients.torch_utils.ZFilter",
             "policy_gradients.torch_utils.RunningStat", "policy_gradients.torch_utils.RewardFilter",
             "policy_gradients.torch_utils.Identity", "gym.envs.mujoco.hopper.HopperEnv", "gym.spaces.box.Box",
             "gym.wrappers.time_limit.TimeLimit"]
    classes = {n: type(n.rsplit(".", 1)[1], (Inert,), {}) for n in names}
    rng_cls = type("RNG", (Inert,), {})
    allowed = [(c, n) for n, c in classes.items()] + [rng_cls, (lambda *a: rng_cls(), "numpy.random._pickle.__randomstate_ctor"),
               (multiarray._reconstruct, "numpy.core.multiarray._reconstruct"),
               (multiarray.scalar, "numpy.core.multiarray.scalar"), np.ndarray, np.dtype,
               *(getattr(np.dtypes, f"{k}DType") for k in ("Bool", "Int32", "Int64", "UInt32", "Float32", "Float64"))]
    with torch.serialization.safe_globals(allowed):
        agent = torch.load(io.BytesIO(HOPPER.read_bytes()), weights_only=True)
    rs = agent["envs"][0].state["state_filter"].state["rs"].state
    mean = np.asarray(rs["_M"], np.float64)
    std = np.sqrt(np.asarray(rs["_S"], np.float64) / (rs["_n"] - 1))
    return {k: v.double().numpy() for k, v in agent["policy_model"].items()}, mean, std


def test_hopper_acts_as_the_released_network_does():
    w, mean, std = _independent_hopper()
    victim = load_victim("liang2022-wocar-ppo-hopper")
    rng = np.random.default_rng(7)
    x = mean + std * rng.normal(scale=4.0, size=(256, len(mean)))  # on and far off the states it saw (clip at 10 std)
    z = np.clip((x - mean) / (std + 1e-8), -10.0, 10.0)
    h = np.tanh(z @ w["affine_layers.0.weight"].T + w["affine_layers.0.bias"])
    h = np.tanh(h @ w["affine_layers.1.weight"].T + w["affine_layers.1.bias"])
    expected = np.clip(h @ w["final_mean.weight"].T + w["final_mean.bias"], -1.0, 1.0)
    diff = np.abs(victim.act(x) - expected).max()
    assert diff < 1e-4, diff
    assert 0.05 < np.mean(np.abs(expected) == 1.0) < 0.95  # the test states exercise the clip and its inside


# ------------------------------------------------------------------------------------------ recurrent victims


def _lstm_reference(victim: RecurrentPPOVictim, xs: np.ndarray) -> np.ndarray:
    """Actions of one episode ``xs`` (T, N) by a float64 numpy LSTM on the victim's own weights, from zeros."""
    step = victim.step
    p = {k: v.double().numpy() for k, v in step.lstm.state_dict().items()}
    we, be = step.embedding.weight.double().numpy(), step.embedding.bias.double().numpy()
    wo, bo = step.output.weight.double().numpy(), step.output.bias.double().numpy()
    mean, denom = step.zfilter.mean.double().numpy(), step.zfilter.denominator.double().numpy()
    k = victim.hidden_size
    h, c, out = np.zeros(k), np.zeros(k), []
    sig = lambda v: 1.0 / (1.0 + np.exp(-v))  # noqa: E731
    for x in xs:
        e = np.clip((x - mean) / denom, -10, 10) @ we.T + be
        g = e @ p["weight_ih_l0"].T + p["bias_ih_l0"] + h @ p["weight_hh_l0"].T + p["bias_hh_l0"]
        i, f, gg, o = sig(g[:k]), sig(g[k : 2 * k]), np.tanh(g[2 * k : 3 * k]), sig(g[3 * k :])
        c = f * c + i * gg
        h = o * np.tanh(c)
        out.append(np.clip(h @ wo.T + bo, victim.act_low, victim.act_high))
    return np.array(out)


def test_lstm_victim_keeps_a_hidden_state_per_row_and_resets_it():
    victim = load_victim("liang2022-wocar-ppo-halfcheetah")
    std = np.asarray(victim.card["obs_scale"])
    rng = np.random.default_rng(1)
    xs = np.asarray(victim.card["obs_normalizer"]["mean"]) + std * rng.normal(size=(16, 12, victim.obs_dim))
    victim.reset(list(range(16)))
    got = np.stack([victim.act(xs[:, t]) for t in range(12)], axis=1)  # (16 rows, 12 steps, M)
    for row in (0, 5, 15):
        np.testing.assert_allclose(got[row], _lstm_reference(victim, xs[row]), atol=1e-4)
    assert np.abs(got[:, 1:] - got[:, :1]).max() > 1e-3  # the memory matters
    victim.reset_rows([5], [5])  # row 5 starts again; row 6 goes on
    again = victim.act(xs[:, 0])
    np.testing.assert_array_equal(again[5], got[5, 0])
    assert np.abs(again[6] - got[6, 0]).max() > 1e-6
    with pytest.raises(RuntimeError, match="reset for 16 rows"):
        victim.act(xs[:3, 0])


@pytest.mark.parametrize("name", ["liang2022-wocar-ppo-halfcheetah", "liang2022-wocar-ppo-hopper"])
@pytest.mark.parametrize("attacker", ["none", "uniform"])
def test_an_episode_alone_is_the_same_episode_among_many(name, attacker, alone_and_batched):
    victim = load_victim(name)
    kw = dict(task=victim.task, eps=0.15, eps_unit="scale", obs_scale=np.asarray(victim.card["obs_scale"]),
              attack_rate=0.5, max_episode_steps=40)
    seeds = [11, 3, 7, 25, 1, 19]
    alone, batched = alone_and_batched(lambda: (NoAttack() if attacker == "none" else UniformNoise(), Passthrough()),
                                       victim, seeds, **kw)
    key = lambda r: (r.return_, r.length, r.attacked_steps, r.terminated)  # noqa: E731
    assert [key(a) for a in alone] == [key(b) for b in batched]
    assert len({r.return_ for r in alone}) == len(seeds)


def test_gradient_attacks_refuse_a_recurrent_victim_clearly_and_work_on_the_mlp_ones():
    from osrl_arena.attacks import make_attacker

    lstm = load_victim("liang2022-wocar-ppo-halfcheetah")
    for name in ("fgsm-action", "pgd-action", "fgsm-critic"):
        with pytest.raises(ConfigError, match="recurrent .an LSTM policy.*hidden state"):
            make_attacker(name, lstm)
    mlp = load_victim("liang2022-wocar-ppo-hopper")
    kw = dict(task=mlp.task, eps=0.075, eps_unit="scale", obs_scale=np.asarray(mlp.card["obs_scale"]), max_episode_steps=30)
    clean = play_episode(NoAttack(), Passthrough(), mlp, seed=0, **kw)
    attacked = play_episode(make_attacker("fgsm-critic", mlp), Passthrough(), mlp, seed=0, **kw)
    assert attacked.attacked_steps > 0 and attacked.return_ != clean.return_


# A fresh process under MKL's AVX2 kernels (its SSE4.2 ones: slow): the LSTM victim's rows through
# osrl_arena.rows.blocked equal a row alone at its position of a block with any filler, and episodes alone
# equal them batched (tests/test_engine.py does the same for the MLP victims).
_CROSS_BLAS = r"""
import numpy as np, torch
torch.set_num_threads(1)
from osrl_arena import Passthrough, UniformNoise, play_episode
from osrl_arena.env.batch import play_batch
from osrl_arena.rows import BLOCK, blocked
from osrl_arena.victims import load_victim

v = load_victim("liang2022-wocar-ppo-halfcheetah")
rng = np.random.default_rng(0)
bad = 0
for m in (5, 21, 40):
    x = torch.as_tensor(rng.normal(size=(m, v.obs_dim)), dtype=torch.float32)
    h, c = (torch.as_tensor(rng.normal(size=(m, v.hidden_size)), dtype=torch.float32) for _ in range(2))
    y = blocked(v.step, x, h, c)
    for k in range(m):
        fill = [torch.as_tensor(rng.normal(size=(BLOCK, t.shape[1])), dtype=torch.float32) for t in (x, h, c)]
        for f, t in zip(fill, (x, h, c)):
            f[k % BLOCK] = t[k]
        bad += not torch.equal(v.step(*fill)[k % BLOCK], y[k])
kw = dict(task=v.task, eps=0.15, eps_unit="scale", obs_scale=np.asarray(v.card["obs_scale"]), attack_rate=0.5,
          max_episode_steps=25)
seeds = [2, 18, 34, 5, 9]
key = lambda r: (r.return_, r.length, r.attacked_steps)
alone = [key(play_episode(UniformNoise(), Passthrough(), v, seed=s, **kw)) for s in seeds]
batched = [key(r) for r in play_batch(UniformNoise(), Passthrough(), v, seeds, **kw)]
print("ALL EQUAL" if bad == 0 and alone == batched else f"MISMATCH rows {bad}, episodes {alone} {batched}")
"""


@pytest.mark.parametrize("isa", ["AVX2", pytest.param("SSE4_2", marks=pytest.mark.slow)])
def test_lstm_rows_and_episodes_equal_alone_and_batched_under_other_blas_settings(isa):
    env = {**os.environ, "MKL_ENABLE_INSTRUCTIONS": isa, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", _CROSS_BLAS], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip().endswith("ALL EQUAL"), done.stdout[-2000:]
