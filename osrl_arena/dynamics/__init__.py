"""Transition models f(x_{t-1}, a_{t-1}) -> x^_t for the OSRL shield: data, models, training, artifacts.

    data = paper_dataset(task, victim, episodes=100, seed=0)        # 100 victim + 100 random episodes
    train, val, test = split_episodes(data, seed=0)                 # by whole episodes
    model, log = fit("mlp", train, val, seed=0)                     # linear | mlp | ensemble | multistep
    sim, _ = fit("sim", train, val, task=task)                      # the simulator itself (dynamics/sim.py)
    scores = rmse(model, test, horizons=(1, 10))                    # open-loop RMSE per feature / overall
    save_dynamics(model, artifact_stem(victim_name, "mlp"), card={...})

The ``train-dynamics`` command (:mod:`osrl_arena.cli.dynamics`) does all of it and writes the card.
"""

from osrl_arena.dynamics.artifact import (
    artifact_stem,
    load_dynamics,
    policies_dir,
    read_card,
    save_dynamics,
    update_card,
)
from osrl_arena.dynamics.data import Transitions, collect, concat, paper_dataset, split_episodes
from osrl_arena.dynamics.evaluation import open_loop_errors, rmse
from osrl_arena.dynamics.models import (
    KINDS,
    LEARNED_KINDS,
    DynamicsModel,
    EnsembleDynamics,
    LinearDynamics,
    MLPDynamics,
    MultistepDynamics,
    build_model,
)
from osrl_arena.dynamics.training import FitConfig, fit

__all__ = [
    "Transitions", "collect", "concat", "paper_dataset", "split_episodes",
    "KINDS", "LEARNED_KINDS", "DynamicsModel", "LinearDynamics", "MLPDynamics", "EnsembleDynamics", "MultistepDynamics",
    "build_model", "FitConfig", "fit", "rmse", "open_loop_errors",
    "save_dynamics", "load_dynamics", "read_card", "update_card", "artifact_stem", "policies_dir",
]
