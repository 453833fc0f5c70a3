"""The arena environment, its tasks, threat model and role views."""

from osrl_arena.env.arena import ArenaEnv, env
from osrl_arena.env.tasks import TASKS, TaskSpec, get_task
from osrl_arena.env.threat import SCHEDULES, Schedule, perturb, resolve_eps

__all__ = ["ArenaEnv", "env", "TASKS", "TaskSpec", "get_task", "SCHEDULES", "Schedule", "perturb", "resolve_eps"]

from osrl_arena.env.play import EpisodeRecord, estimate_obs_std, play_episode, role_seeds  # noqa: E402
from osrl_arena.env.role import RoleEnv, role_env  # noqa: E402

__all__ += ["EpisodeRecord", "estimate_obs_std", "play_episode", "role_seeds", "RoleEnv", "role_env"]

from osrl_arena.env.batch import play_batch  # noqa: E402

__all__ += ["play_batch"]
