"""Observation layouts of older task versions on the v5 physics, as Gymnasium tasks of their own.

SA_DDPG's released agents (Zhang et al., NeurIPS 2020) were trained on the ``-v2`` MuJoCo tasks of old gym.
Two of those observations differ from v5's:

=====================  ========  ============================================================================
task id                features  observation
=====================  ========  ============================================================================
``sa_ddpg/Ant-v5``     111       Ant-v5 without contact forces (``include_cfrc_ext_in_observation=False``:
                                 27 features of position and velocity), then 84 zeros: Ant-v2's contact
                                 forces, which were all zeros under mujoco-py >= 2.0 (gym issues 1636, 2593),
                                 so the released agents only ever saw zeros there
``sa_ddpg/Reacher-v5`` 11        Reacher-v5's 10 features, then one 0: Reacher-v2's fingertip-minus-target z,
                                 always 0 (v5 dropped it)
=====================  ========  ============================================================================

Hopper, Walker2d and InvertedPendulum have the same layout in v2 and v5 and need no variant. The variants
are subclasses of Gymnasium's own v5 environments that only append the constant features, so they step
the same physics and give the same rewards, and the arena (which steps the unwrapped env) sees the layout.
The namespace ``sa_ddpg/`` names whose layout it is; a victim card names the task id it was made for, so a
victim run in the other layout is refused (its observation size differs).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.envs.mujoco.ant_v5 import AntEnv
from gymnasium.envs.mujoco.reacher_v5 import ReacherEnv

#: Ant-v2's contact-force block: 14 bodies x 6, all zeros under mujoco-py >= 2.0.
ANT_V2_ZERO_FEATURES = 84
#: Reacher-v2's fingertip-minus-target z, always 0.
REACHER_V2_ZERO_FEATURES = 1


def _padded_space(base: spaces.Box, zeros: int) -> spaces.Box:
    low = np.concatenate([base.low, np.full(zeros, -np.inf)])
    high = np.concatenate([base.high, np.full(zeros, np.inf)])
    return spaces.Box(low, high, dtype=np.float64)


class AntV2LayoutEnv(AntEnv):
    """Ant-v5 physics in Ant-v2's 111-feature observation layout (module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        if kwargs.pop("include_cfrc_ext_in_observation", False):
            raise ValueError("sa_ddpg/Ant-v5 has no contact forces in its observation (Ant-v2's were zeros)")
        super().__init__(include_cfrc_ext_in_observation=False, **kwargs)
        self.observation_space = _padded_space(self.observation_space, ANT_V2_ZERO_FEATURES)
        self.observation_structure = {**self.observation_structure, "v2_zero_contact_forces": ANT_V2_ZERO_FEATURES}

    def _get_obs(self) -> np.ndarray:
        return np.concatenate([super()._get_obs(), np.zeros(ANT_V2_ZERO_FEATURES)])


class ReacherV2LayoutEnv(ReacherEnv):
    """Reacher-v5 physics in Reacher-v2's 11-feature observation layout (module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.observation_space = _padded_space(self.observation_space, REACHER_V2_ZERO_FEATURES)

    def _get_obs(self) -> np.ndarray:
        return np.concatenate([super()._get_obs(), np.zeros(REACHER_V2_ZERO_FEATURES)])
