"""Probe (issue 14): the drift-aware attacker's shrink (and objective) against osrl-drift and osrl-drift-projected,
a few batched episodes (seeds 0..n-1) at the coordinates of experiments/drift_aware.toml. Log:
runs/logs/drift_aware_sweep.txt.

    python experiments/drift_aware_sweep.py TASK VICTIM EPS EPISODES SHRINKS OBJECTIVE
    python experiments/drift_aware_sweep.py Hopper-v5 zhang2020-ddpg-hopper 0.075 8 1,0.5,0.25 action
"""
import numpy as np, torch, sys, time
torch.set_num_threads(1)
from osrl_arena.attacks.drift_aware import DriftAware
from osrl_arena.shields.presets import make_shield
from osrl_arena.env import ArenaEnv
from osrl_arena.env.batch import play_batch
from osrl_arena.victims import load_victim
task, V, eps = sys.argv[1], sys.argv[2], float(sys.argv[3]); n=int(sys.argv[4]); obj=sys.argv[6]
victim=load_victim(V)
for preset in ("osrl-drift","osrl-drift-projected"):
  for rho in [float(r) for r in sys.argv[5].split(",")]:
    t=time.time()
    arenas=[ArenaEnv(task=task, eps=eps, eps_unit="scale", obs_scale=victim.card["obs_scale"]) for _ in range(n)]
    spec=arenas[0].spec
    for e in arenas[1:]: e.spec=spec
    victim.setup(spec)
    sh=make_shield(preset,V); a=DriftAware(victim, sh, objective=obj, shrink=rho); sh.setup(spec); a.setup(spec)
    recs=play_batch(a,sh,victim,list(range(n)),arenas=arenas)
    R=np.array([r.return_ for r in recs]); al=sum(r.detected_attacked for r in recs)/max(1,sum(r.attacked_steps for r in recs))
    print(task,preset,obj,rho,"mean",round(R.mean(),1),"alarm",round(al,3),"len",np.mean([r.length for r in recs]), round(time.time()-t,1),"s",flush=True)
