"""Probe (README, walker from supine): train node 1 of a finished walker run from
its saved pristine root (RUN/best) and its rho_1 (RUN/graph.json) for a few PPO updates, and
print per update how many episodes ended, how many by hand-over, and how many steps after the
start those hand-overs came; first, the share of rho_1's starts already inside V_0's zone.

    PYTHONPATH=. python benchmark/node1_probe.py runs/walker-c-s5 5 12   # RUN SEED UPDATES [k=v,...]
"""
import dataclasses
import json
import sys
from pathlib import Path
import numpy as np, torch
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import relay, ppo

src, seed, n_updates = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
variant = sys.argv[4] if len(sys.argv) > 4 else "base"
task = relay.TASKS["walker"]()
changes = {}
for kv in variant.split(","):
    if "=" in kv:
        k, v = kv.split("=")
        changes[k] = float(v)
if any(k in ppo.PPOConfig.__dataclass_fields__ for k in changes):
    task.ppo = dataclasses.replace(task.ppo, **{k: (int(v) if k in ("n_steps", "epochs", "minibatch") else v)
                                              for k, v in changes.items() if k in ppo.PPOConfig.__dataclass_fields__})
for k, v in changes.items():
    for group in (task, task.schedule):
        if k in group.__dataclass_fields__ and k not in ppo.PPOConfig.__dataclass_fields__:
            setattr(group, k, type(getattr(group, k))(v))
graph = relay.load_graph(task, src / "best", seed)[:1]
g = json.loads((src / "graph.json").read_text())
n1 = g["nodes"][1]
mu, sigma = np.array(n1["mu"]), np.array(n1["sigma"])
print("mu_1", np.round(mu, 3).tolist(), flush=True)
# start-in-zone fraction of rho_1
st = task.sample_states(mu, sigma, 2000, np.random.default_rng(0))
obs = np.stack([task.obs_of_state(s) for s in st])
inz, v = relay.in_zone(task, graph[0], obs)
print(f"rho_1 samples already in V_0's zone: {100*inz.mean():.1f}%", flush=True)

orig = ppo.PPO.rollout
def rollout(self):
    batch, fin = orig(self)
    ho = [f for f in fin if f[2]]
    lens = [f[1] for f in ho]
    rollout.stats = (len(fin), len(ho), np.mean(lens) if lens else float("nan"),
                     np.mean([l <= 2 for l in lens]) if lens else float("nan"),
                     float(torch.exp(self.agent.log_std.detach()).mean()), float(self.agent.ret_std))
    return batch, fin
ppo.PPO.rollout = rollout
task.schedule.node_eval_every = 10 ** 6
def on_update(samples):
    n, h, L, early, std, rs = rollout.stats
    print(f"{variant} samples {samples:7d} ended {n:3d} handed {h:3d} ({100*h/max(n,1):5.1f}%) "
          f"mean hand-over step {L:6.1f} at step<=2 {early:4.2f} std {std:.3f} ret_std {rs:8.1f}", flush=True)
relay.train_node(task, graph, mu, sigma, 0, relay.node_seed(seed, 1), log=lambda *a: None,
                 budget=n_updates * 2048, on_update=on_update, early_stop=False)
