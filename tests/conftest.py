import os

# Offscreen MuJoCo rendering without a display (osmesa is not installed on these machines).
os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

torch.set_num_threads(1)
