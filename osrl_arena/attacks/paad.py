"""PA-AD (Sun et al., ICLR 2022): a learned *director* picks where to push the victim's action, a gradient
*actor* finds the eps-bounded observation perturbation that pushes it there.

* **Director**: a policy (SB3 PPO, trained in :class:`DirectorView`, the attacker role view whose action is
  a direction) maps the attacker observation ``[x_t, t/T, budget left, allowed]`` to a direction
  ``d`` in ``[-1, 1]^M``, in the victim's action space with every dimension in units of its half-range.
  Learning a direction (M numbers) instead of a perturbation (N numbers) is PA-AD's point: the search space
  is the victim's action space, where the attacker's choices matter, not its observation space.
* **Actor**: PGD in the eps-ball intersected with the observation bounds (random start, ``steps`` signed-
  gradient steps of eps / steps, the best point evaluated kept, as :mod:`osrl_arena.attacks.pgd`) maximising

      J(a) = cos(D, d) + ||D||_2,   D = (pi(x + eps * a) - pi(x)) / s

  with ``s`` the action half-range: the cosine turns the victim's action change toward ``d``, the norm
  makes it large. This is the objective of PA-AD's released MuJoCo code (``perturb_obs_fgsm``: cosine
  similarity plus the L2 norm of the action change), which takes a single signed step from a random start;
  here ``steps`` steps (default 10) and the best iterate, so the actor is never weaker than that step.

The same :class:`PAAD` object is the actor during training (:class:`DirectorView`) and the shipped
attacker, seeded per episode as the batched engine seeds an attacker, so a director plays in a tournament
exactly as it was trained. Load a shipped director with ``make_attacker("learned:PATH", victim)``: its card
says ``method: "paad"`` (:func:`osrl_arena.attacks.learned.load_learned`).

Randomness: one ``uniform(-1, 1, N)`` draw per row per step from the row's generator (the random start).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from osrl_arena.agents import ArenaSpec
from osrl_arena.attacks.common import AscentResult, Objective
from osrl_arena.attacks.learned import check_policy
from osrl_arena.attacks.pgd import PGD
from osrl_arena.env.arena import as_action, shape_check
from osrl_arena.env.role import History, RoleEnv
from osrl_arena.env.threat import check_finite
from osrl_arena.errors import ArenaError, ConfigError


class DirectionObjective(Objective):
    """``J = cos(D, d) + ||D||_2`` with ``D`` the victim's action change in half-range units; its reference
    is ``[pi(x), d]`` per row (:meth:`directed`)."""

    def directed(self, x: np.ndarray, directions: np.ndarray, row_ids: np.ndarray | None) -> torch.Tensor:
        d = torch.as_tensor(directions, dtype=torch.float32, device=self.device)
        return torch.cat([self.reference(x, row_ids), d], dim=-1)

    def value(self, act: torch.Tensor, ref: torch.Tensor, row_ids: np.ndarray | None) -> torch.Tensor:
        m = act.shape[1]
        change = (act - ref[:, :m]) / self._scale
        cos = torch.nn.functional.cosine_similarity(change, ref[:, m:], dim=-1)
        return cos + torch.linalg.vector_norm(change, dim=-1)


class PAAD(PGD):
    """``PAAD(victim, director=None, history=1, steps=10)``: PA-AD; see the module docstring.

    ``director``: a loaded attacker policy (:func:`osrl_arena.attacks.learned.load_policy`) trained on
    ``history`` stacked attacker observations. Without one, the attacker acts only through
    :meth:`act_toward` (as in :class:`DirectorView`, where the director is the policy being trained).
    """

    objective_class = DirectionObjective

    def __init__(self, victim: Any, director: Any = None, history: int = 1, steps: int = 10) -> None:
        super().__init__(victim, "action", steps=steps)  # PGD's defaults: step eps / steps, best point kept
        self.policy = director
        self.history = int(history)
        self._frames = History(self.history)
        self.name = "paad" if director is None else f"learned:{director.name}"
        self.path = getattr(director, "path", None)

    def setup(self, spec: ArenaSpec) -> None:
        if self.policy is not None:
            check_policy(self.policy, self.history, "paad", spec)
        super().setup(spec)

    def reset(self, seeds: Any) -> None:
        super().reset(seeds)
        self._frames.reset()

    def reset_rows(self, rows: Any, seeds: Any) -> None:
        super().reset_rows(rows, seeds)
        self._frames.reset_rows(rows)

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self.policy is None:
            raise ConfigError("a PA-AD actor without a director acts only through act_toward(obs, directions)")
        stacked = self._frames.push(obs)
        d = np.asarray(self.policy.act(stacked), dtype=np.float64).reshape(len(stacked), self._spec().act_dim)
        return self.act_toward(obs, d)

    def act_toward(self, obs: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """The perturbations (n, N) that push the victim's actions toward ``directions`` (n, M), clipped to [-1, 1]."""
        d = np.clip(np.nan_to_num(np.asarray(directions, dtype=np.float64)), -1.0, 1.0)
        return self._attack(
            obs, lambda x, lo, hi, u, row_ids: self.attack_rows(x, lo, hi, u, row_ids=row_ids, directions=d[row_ids])
        )

    def attack_rows(
        self, x: np.ndarray, lo: np.ndarray, hi: np.ndarray, u: np.ndarray, values: bool = False,
        row_ids: np.ndarray | None = None, directions: np.ndarray | None = None,
    ) -> AscentResult:
        """PGD on rows ``x`` (R, N) inside the box ``[lo, hi]`` (a-units), toward ``directions`` (R, M)."""
        if directions is None:
            raise ConfigError("PA-AD's actor needs one direction per row")
        obj = self._objective()
        assert isinstance(obj, DirectionObjective)
        ids = np.arange(len(x)) if row_ids is None else np.asarray(row_ids)
        return super().attack_rows(x, lo, hi, u, row_ids=ids, ref=obj.directed(x, directions, ids))

    def __repr__(self) -> str:
        sha = getattr(self.policy, "sha256", "")
        return f"PAAD({str(self.path)!r}, steps={self.steps}, sha256={sha[:12]}...)" if self.policy else f"PAAD(steps={self.steps})"


class DirectorView(gym.Wrapper):
    """The attacker role view for PA-AD's director: the action is a direction ``d`` in ``[-1, 1]^M``, which
    :class:`PAAD`'s actor turns into the perturbation the arena receives; observation and reward are the
    attacker view's. Wrap an unstacked attacker :class:`~osrl_arena.env.role.RoleEnv` (stack afterwards
    with :func:`osrl_arena.env.role.stack_history`)."""

    def __init__(self, env: gym.Env, victim: Any, steps: int = 10) -> None:
        super().__init__(env)
        role = env.unwrapped
        if not isinstance(role, RoleEnv) or role.role != "attacker":
            raise ArenaError(f"DirectorView wraps the attacker role view (a RoleEnv with role 'attacker'), got {env!r}")
        spec = role.arena.spec
        self.actor = PAAD(victim, steps=steps)
        self.actor.setup(spec)
        self.action_space = spaces.Box(-1.0, 1.0, (spec.act_dim,), np.float64)
        self._obs: np.ndarray | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        role = self.env.unwrapped
        # The actor's rows seeded as the batched engine seeds this episode's attacker.
        self.actor.reset(role.layout.seeds([role.episode_seeds["attacker"]]))
        self._obs = np.asarray(obs, dtype=np.float64)
        return obs, info

    def step(self, action: np.ndarray):
        if self._obs is None:
            raise ArenaError("step() called before reset(); call env.reset(seed=...) first")
        m = self.action_space.shape[0]
        d = shape_check("attacker", as_action("attacker", action), m)
        check_finite("attacker", d, allow_inf=True)
        layout = self.env.unwrapped.layout
        a = self.actor.act_toward(layout.batch(self._obs[None]), layout.batch(d[None]))[layout.rows][0]
        obs, reward, terminated, truncated, info = self.env.step(a)
        self._obs = np.asarray(obs, dtype=np.float64)
        return obs, reward, terminated, truncated, info
