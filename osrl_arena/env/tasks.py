"""Task registry: the MuJoCo tasks of the arena and their paper eps levels.

Paper eps levels are from Table 1 of the OSRL paper (raw observation units); SA-DDPG's standard eps from
Zhang et al. (2020), Table 1 (the value their robust agents were trained with).
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass

from osrl_arena.errors import ArenaError


@dataclass(frozen=True)
class TaskSpec:
    """One arena task.

    Attributes:
        task: the Gymnasium id.
        paper_eps: eps levels of the OSRL paper's Table 1 (small, middle, large), raw units.
        sa_ddpg_eps: SA-DDPG's standard eps for this task, or None.
        max_episode_steps: the task's time limit T.
        physics: the Gymnasium task whose physics it steps, for a layout variant (:mod:`osrl_arena.env.layouts`);
            else the task itself.
        layout: one line on the observation layout of a variant ("" for the task's own).
    """

    task: str
    paper_eps: tuple[float, ...]
    sa_ddpg_eps: float | None
    max_episode_steps: int
    physics: str = ""
    layout: str = ""

    @property
    def base_task(self) -> str:
        return self.physics or self.task

    @property
    def small_eps(self) -> float:
        return self.paper_eps[0]

    @property
    def middle_eps(self) -> float:
        return self.paper_eps[len(self.paper_eps) // 2]

    @property
    def large_eps(self) -> float:
        return self.paper_eps[-1]


TASKS: dict[str, TaskSpec] = {
    spec.task: spec
    for spec in (
        TaskSpec("InvertedPendulum-v5", (0.3, 1.5, 5.0), 0.3, 1000),
        TaskSpec("Hopper-v5", (0.075, 1.0, 2.5), 0.075, 1000),
        TaskSpec("Ant-v5", (0.2, 1.0, 2.5), 0.2, 1000),
        TaskSpec("Reacher-v5", (1.5, 2.5, 7.5), 1.5, 50),
        # Not in the paper's Table 1: eps levels follow SA-DDPG's standard eps x (1, 10, 25).
        TaskSpec("Walker2d-v5", (0.05, 0.5, 1.25), 0.05, 1000),
        TaskSpec("HalfCheetah-v5", (0.15, 1.0, 2.5), 0.15, 1000),
        # The paper's table says "Pendulum"; its text describes InvertedPendulum. Both are supported.
        TaskSpec("Pendulum-v1", (0.1, 0.5, 1.0), None, 200),
        # SA_DDPG's (v2) observation layouts on the v5 physics, for its released agents (osrl_arena.env.layouts).
        TaskSpec(
            "sa_ddpg/Ant-v5", (0.2, 1.0, 2.5), 0.2, 1000, physics="Ant-v5",
            layout="Ant-v2's 111 features: Ant-v5 without contact forces (27), then 84 zeros",
        ),
        TaskSpec(
            "sa_ddpg/Reacher-v5", (1.5, 2.5, 7.5), 1.5, 50, physics="Reacher-v5",
            layout="Reacher-v2's 11 features: Reacher-v5's 10, then one 0",
        ),
    )
}

#: Entry points of the layout variants (imported by Gymnasium only when one is made).
_LAYOUT_ENTRY_POINTS = {
    "sa_ddpg/Ant-v5": "osrl_arena.env.layouts:AntV2LayoutEnv",
    "sa_ddpg/Reacher-v5": "osrl_arena.env.layouts:ReacherV2LayoutEnv",
}


def register_layouts() -> None:
    """Register the layout variants with Gymnasium, so ``gymnasium.make("sa_ddpg/Ant-v5")`` works (idempotent)."""
    import gymnasium as gym

    for env_id, entry_point in _LAYOUT_ENTRY_POINTS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=TASKS[env_id].max_episode_steps)


register_layouts()


def get_task(task: str) -> TaskSpec:
    """Return the spec of ``task``, or raise ``ArenaError`` with the closest known ids."""
    try:
        return TASKS[task]
    except KeyError:
        close = difflib.get_close_matches(task, list(TASKS), n=3)
        hint = f" Did you mean {', '.join(close)}?" if close else ""
        raise ArenaError(
            f"unknown task {task!r}: expected one of {', '.join(TASKS)}.{hint}"
        ) from None
