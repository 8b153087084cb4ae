"""Benchmark: our PPO against stable-baselines3's PPO, same env, same hyperparameters.

Not a test and not a dependency: run it in an environment that also has
stable-baselines3 (pip install stable-baselines3), e.g.

    python benchmark/ppo_vs_sb3.py --steps 50000 --seeds 3

For each env (our cartpole swing-up from its default hanging start, gymnasium's Pendulum-v1)
and seed it trains both PPOs for the same budget with 8 env copies, 2048 steps per update,
10 epochs, minibatch 64, 2x64 tanh MLPs, observation and reward normalisation, and
measures training env steps per second (rollout + update) and the mean return of the
deterministic policy over 10 evaluation episodes. It also reports the raw env step rate (the
upper limit) and where our PPO spends its time. Prints a table and writes
benchmark/results/ppo_vs_sb3.{csv,json}.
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


def run_ours(env_id, steps, seed, cfg: PPOConfig):
    torch.manual_seed(seed)
    ppo = PPO([make(env_id)] * cfg.n_envs, cfg, seed=seed)
    t_roll = t_upd = 0.0
    per_update = cfg.n_envs * cfg.n_steps
    n_updates = max(1, steps // per_update)
    t0 = time.perf_counter()
    for u in range(n_updates):  # PPO.learn's loop, timed in its two halves
        t = time.perf_counter()
        batch, _ = ppo.rollout()
        t_roll += time.perf_counter() - t
        t = time.perf_counter()
        ppo.update(batch, cfg.lr * (1 - u / n_updates))
        t_upd += time.perf_counter() - t
    wall = time.perf_counter() - t0
    ret = evaluate(lambda o: ppo.agent.act(o[None])[0], env_id)
    return {"steps_per_s": ppo.samples / wall, "return": ret, "rollout_s": t_roll, "update_s": t_upd,
            "samples": ppo.samples}


def run_sb3(env_id, steps, seed):
    from stable_baselines3 import PPO as SB3PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = VecNormalize(make_vec_env(make(env_id), n_envs=N_ENVS, seed=seed, vec_env_cls=DummyVecEnv), gamma=0.99)
    model = SB3PPO("MlpPolicy", venv, n_steps=N_STEPS, batch_size=MINIBATCH, n_epochs=EPOCHS, learning_rate=lambda f: 3e-4 * f,
                   gamma=0.99, gae_lambda=0.95, clip_range=0.2, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5,
                   policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh),
                   seed=seed, device="cpu", verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=(steps // (N_ENVS * N_STEPS)) * N_ENVS * N_STEPS)
    wall = time.perf_counter() - t0
    venv.training = False

    def act(o):
        return model.predict(venv.normalize_obs(o[None]), deterministic=True)[0][0]

    return {"steps_per_s": model.num_timesteps / wall, "return": evaluate(act, env_id), "samples": model.num_timesteps}


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=50_000, help="training budget per run")
    p.add_argument("--seeds", type=int, default=3)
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
        for seed in range(args.seeds):
            ours = run_ours(env_id, args.steps, seed, cfg)
            sb3 = run_sb3(env_id, args.steps, seed)
            env_s = ours["samples"] / raw
            rows.append({"env": name, "seed": seed, "steps": ours["samples"], "raw_env_steps_per_s": round(raw),
                         "ours_steps_per_s": round(ours["steps_per_s"]), "sb3_steps_per_s": round(sb3["steps_per_s"]),
                         "speed_ratio": round(ours["steps_per_s"] / sb3["steps_per_s"], 2),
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
    meta = {"date": time.strftime("%Y-%m-%d"), "machine": platform.processor() or platform.machine(),
            "cpus": torch.get_num_threads(), "minibatch_ours": args.minibatch, "rows": rows}
    (args.out / "ppo_vs_sb3.json").write_text(json.dumps(meta, indent=1))
    print(f"\n{'env':<9} {'seed':>4} {'raw env/s':>9} {'ours/s':>7} {'sb3/s':>7} {'ratio':>5} {'ours R':>8} {'sb3 R':>8}"
          f" {'phys':>5} {'infer':>5} {'update':>6}")
    for r in rows:
        print(f"{r['env']:<9} {r['seed']:>4} {r['raw_env_steps_per_s']:>9} {r['ours_steps_per_s']:>7} {r['sb3_steps_per_s']:>7}"
              f" {r['speed_ratio']:>5} {r['ours_return']:>8} {r['sb3_return']:>8} {r['ours_share_physics']:>5}"
              f" {r['ours_share_inference']:>5} {r['ours_share_update']:>6}")


if __name__ == "__main__":
    main()
