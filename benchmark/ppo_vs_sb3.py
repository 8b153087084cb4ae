"""Benchmark: our PPO against stable-baselines3's PPO, same env, same hyperparameters.

Not a test and not a dependency: run it in an environment that also has
stable-baselines3 (pip install stable-baselines3), e.g.

    python benchmark/ppo_vs_sb3.py --steps 50000 --seeds 3

For each env (our cartpole swing-up from its default hanging start, our hopper standing,
gymnasium's Pendulum-v1) and seed it trains both PPOs for the same budget with 8 env copies,
2048 steps per update, 10 epochs, minibatch 64, 2x64 tanh MLPs, observation and reward
normalisation, and measures training env steps per second (rollout + update) and the mean
return of the deterministic policy over 10 evaluation episodes. The two are trained in
alternation, update by update (see `run_pair`), so that the ratio compares them on the same
machine state. It also reports the raw env step rate (the upper limit) and where our PPO
spends its time. Prints a table and writes benchmark/results/ppo_vs_sb3.{csv,json}.
"""
from __future__ import annotations

import argparse
import csv
import json
import platform
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import envs  # noqa: E402,F401  (registers RelayCartpoleSwingUp-v0)
from ppo import PPO, PPOConfig  # noqa: E402
from env_speed import step_rate  # noqa: E402  (benchmark/ is on sys.path when run as a script)

ENVS = {"cartpole": "RelayCartpoleSwingUp-v0", "hopper": "RelayHopper-v0", "pendulum": "Pendulum-v1"}
N_ENVS, N_STEPS, EPOCHS, MINIBATCH = 8, 256, 10, 64


def make(env_id):
    return lambda: gym.make(env_id, disable_env_checker=True)


def evaluate(act, env_id, episodes=10, seed=10_000):
    env, total = make(env_id)(), []
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        done, ret = False, 0.0
        while not done:
            obs, r, term, trunc, _ = env.step(act(obs))
            ret, done = ret + r, term or trunc
        total.append(ret)
    return float(np.mean(total))


class OursRun:
    """Our PPO, driven one update at a time (PPO.learn's loop, timed in its two halves)."""

    def __init__(self, env_id, steps, seed, cfg: PPOConfig):
        torch.manual_seed(seed)
        self.env_id, self.cfg = env_id, cfg
        self.ppo = PPO([make(env_id)] * cfg.n_envs, cfg, seed=seed)
        self.n_updates = max(1, steps // (cfg.n_envs * cfg.n_steps))
        self.rollout_s = self.update_s = 0.0

    def update(self, u: int) -> float:
        t0 = time.perf_counter()
        batch, _ = self.ppo.rollout()
        t1 = time.perf_counter()
        self.ppo.update(batch, self.cfg.lr * (1 - u / self.n_updates))
        t2 = time.perf_counter()
        self.rollout_s, self.update_s = self.rollout_s + t1 - t0, self.update_s + t2 - t1
        return t2 - t0

    def finish(self) -> dict:
        ret = evaluate(lambda o: self.ppo.agent.act(o[None])[0], self.env_id)
        return {"return": ret, "rollout_s": self.rollout_s, "update_s": self.update_s, "samples": self.ppo.samples}


class SB3Run:
    """stable-baselines3's PPO, driven one update at a time: the body of its
    OnPolicyAlgorithm.learn loop (collect_rollouts, progress, dump_logs, train), unchanged."""

    def __init__(self, env_id, steps, seed):
        from stable_baselines3 import PPO as SB3PPO
        from stable_baselines3.common.env_util import make_vec_env
        from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

        self.env_id = env_id
        self.venv = VecNormalize(make_vec_env(make(env_id), n_envs=N_ENVS, seed=seed, vec_env_cls=DummyVecEnv),
                                 gamma=0.99)
        self.model = SB3PPO("MlpPolicy", self.venv, n_steps=N_STEPS, batch_size=MINIBATCH, n_epochs=EPOCHS,
                            learning_rate=lambda f: 3e-4 * f, gamma=0.99, gae_lambda=0.95, clip_range=0.2,
                            ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5,
                            policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh),
                            seed=seed, device="cpu", verbose=0)
        self.total = (steps // (N_ENVS * N_STEPS)) * N_ENVS * N_STEPS
        self.total, self.callback = self.model._setup_learn(self.total, None, True, "PPO", False)
        self.callback.on_training_start(locals(), globals())
        self.iteration = 0

    def update(self, u: int) -> float:
        m, t0 = self.model, time.perf_counter()
        m.collect_rollouts(m.env, self.callback, m.rollout_buffer, n_rollout_steps=m.n_steps)
        self.iteration += 1
        m._update_current_progress_remaining(m.num_timesteps, self.total)
        m.dump_logs(self.iteration)
        m.train()
        return time.perf_counter() - t0

    def finish(self) -> dict:
        self.callback.on_training_end()
        self.venv.training = False

        def act(o):
            return self.model.predict(self.venv.normalize_obs(o[None]), deterministic=True)[0][0]

        return {"return": evaluate(act, self.env_id), "samples": self.model.num_timesteps}


def run_pair(env_id, steps, seed, cfg: PPOConfig) -> tuple[dict, dict]:
    """Train both for the same budget, alternating update by update (ours first on even
    updates, SB3 first on odd ones), so that both see the same machine: on a shared 2-core
    machine the speed of identical work drifts by up to 2x within a minute, which made
    back-to-back whole runs differ by more than the gap being measured. Each run computes
    exactly what it computes alone (neither touches the other's random streams after set-up)."""
    ours, sb3 = OursRun(env_id, steps, seed, cfg), SB3Run(env_id, steps, seed)
    t_ours, t_sb3 = [], []
    for u in range(ours.n_updates):
        if u % 2 == 0:
            t_ours.append(ours.update(u))
            t_sb3.append(sb3.update(u))
        else:
            t_sb3.append(sb3.update(u))
            t_ours.append(ours.update(u))
    a, b = ours.finish(), sb3.finish()
    a.update(steps_per_s=a["samples"] / sum(t_ours), wall_s=sum(t_ours))
    b.update(steps_per_s=b["samples"] / sum(t_sb3), wall_s=sum(t_sb3))
    a["pair_ratios"] = np.array(t_sb3) / np.array(t_ours)  # per update: SB3's seconds / ours
    return a, b


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=50_000, help="training budget per run")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--first-seed", type=int, default=0, help="seeds are first-seed .. first-seed + seeds - 1")
    p.add_argument("--envs", default="cartpole,pendulum", help=f"comma-separated, from {sorted(ENVS)}")
    p.add_argument("--minibatch", type=int, default=MINIBATCH, help="our PPO's minibatch (SB3 keeps 64)")
    p.add_argument("--out", type=Path, default=ROOT / "benchmark" / "results")
    args = p.parse_args()
    torch.set_num_threads(1)
    cfg = PPOConfig(n_envs=N_ENVS, n_steps=N_STEPS, epochs=EPOCHS, minibatch=args.minibatch, hidden=(64, 64))
    rows = []
    for name in args.envs.split(","):
        env_id = ENVS[name]
        raw = step_rate(env_id, 20_000)
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            ours, sb3 = run_pair(env_id, args.steps, seed, cfg)
            q25, q50, q75 = np.quantile(ours.pop("pair_ratios"), [0.25, 0.5, 0.75])
            env_s = ours["samples"] / raw
            rows.append({"env": name, "seed": seed, "steps": ours["samples"], "raw_env_steps_per_s": round(raw),
                         "ours_steps_per_s": round(ours["steps_per_s"]), "sb3_steps_per_s": round(sb3["steps_per_s"]),
                         "speed_ratio": round(ours["steps_per_s"] / sb3["steps_per_s"], 2),
                         "update_ratio_q25_q50_q75": f"{q25:.2f}/{q50:.2f}/{q75:.2f}",
                         "ours_s": round(ours["wall_s"], 2), "sb3_s": round(sb3["wall_s"], 2),
                         "ours_return": round(ours["return"], 1), "sb3_return": round(sb3["return"], 1),
                         "ours_share_physics": round(env_s / (ours["rollout_s"] + ours["update_s"]), 2),
                         "ours_share_inference": round((ours["rollout_s"] - env_s) / (ours["rollout_s"] + ours["update_s"]), 2),
                         "ours_share_update": round(ours["update_s"] / (ours["rollout_s"] + ours["update_s"]), 2)})
            print(rows[-1], flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "ppo_vs_sb3.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    summed = {}  # per env: all seeds' SB3 seconds / all seeds' our seconds (same samples)
    for name in dict.fromkeys(r["env"] for r in rows):
        mine = [r for r in rows if r["env"] == name]
        summed[name] = round(sum(r["sb3_s"] for r in mine) / sum(r["ours_s"] for r in mine), 2)
    meta = {"date": time.strftime("%Y-%m-%d"), "machine": platform.processor() or platform.machine(),
            "cpus": torch.get_num_threads(), "minibatch_ours": args.minibatch, "interleaved": "update by update",
            "summed_ratio": summed, "rows": rows}
    (args.out / "ppo_vs_sb3.json").write_text(json.dumps(meta, indent=1))
    print(f"\n{'env':<9} {'seed':>4} {'raw env/s':>9} {'ours/s':>7} {'sb3/s':>7} {'ratio':>5} {'per update q25/50/75':>20}"
          f" {'ours R':>8} {'sb3 R':>8} {'phys':>5} {'infer':>5} {'update':>6}")
    for r in rows:
        print(f"{r['env']:<9} {r['seed']:>4} {r['raw_env_steps_per_s']:>9} {r['ours_steps_per_s']:>7} {r['sb3_steps_per_s']:>7}"
              f" {r['speed_ratio']:>5} {r['update_ratio_q25_q50_q75']:>20} {r['ours_return']:>8} {r['sb3_return']:>8}"
              f" {r['ours_share_physics']:>5} {r['ours_share_inference']:>5} {r['ours_share_update']:>6}")
    print("summed over seeds (SB3 seconds / ours):", ", ".join(f"{k} {v}x" for k, v in summed.items()))


if __name__ == "__main__":
    main()
