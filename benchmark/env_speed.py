"""Benchmark: env steps per second with random actions, our pymunk envs beside MuJoCo's.

    python benchmark/env_speed.py [--steps 20000]

MuJoCo's Hopper-v5 and Walker2d-v5 are measured in the same run when `gymnasium[mujoco]`
is installed (it is not a project dependency); otherwise they are skipped. Each env is
created with gymnasium.make (time limit on, env checker off) and stepped with uniform
random actions, resetting at episode ends. Prints a table and writes
benchmark/results/env_speed.{csv,json}. A stability sweep of our robots (random and
saturated actions, from standing and supine: max joint drift, max ground penetration,
NaN), for the hopper, walker and humanoid, runs with --stability N.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import envs  # noqa: E402,F401  (registers the Relay* envs)

ENVS = ["RelayCartpoleSwingUp-v0", "RelayHopper-v0", "RelayWalker2D-v0", "RelayPlanarHumanoid-v0", "Hopper-v5",
        "Walker2d-v5"]
ROBOTS = ["RelayHopper-v0", "RelayWalker2D-v0", "RelayPlanarHumanoid-v0"]


def step_rate(env_id: str, n: int) -> float:
    env = gym.make(env_id, disable_env_checker=True)
    env.reset(seed=0)
    acts = np.random.default_rng(0).uniform(-1, 1, (n, *env.action_space.shape)).astype(np.float32)
    t = time.perf_counter()
    for a in acts:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return n / (time.perf_counter() - t)


def stability(n: int) -> list[dict]:
    rows = []
    cases = [(env_id, start, mode) for env_id in ROBOTS for start in ("standing", "supine")
             for mode in ("random", "saturated")]
    for env_id, start, mode in cases:
        env = gym.make(env_id, disable_env_checker=True)
        env.reset(seed=0, options={"start": start})
        e, rng = env.unwrapped, np.random.default_rng(0)
        n_ends = 2 * len(e.links)
        drift = pen = 0.0
        finite = True
        for _ in range(n):
            a = rng.uniform(-1, 1, e.n_joints)
            obs, _, term, trunc, _ = env.step(np.sign(a) if mode == "saturated" else a)
            finite &= bool(np.all(np.isfinite(obs)))
            drift = max(drift, max((j.a.local_to_world(j.anchor_a) - j.b.local_to_world(j.anchor_b)).length
                                   for j in e.joints))
            pen = max(pen, -float(e.constraint(e.state[None])[0, :n_ends].min()))
            if term or trunc:
                env.reset(options={"start": start})
        rows.append({"env": env_id, "start": start, "actions": mode, "steps": n,
                     "max_joint_drift_cm": round(100 * drift, 2), "max_penetration_cm": round(100 * pen, 2),
                     "all_finite": finite})
        print(rows[-1], flush=True)
    return rows


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--stability", type=int, default=0, help="steps per case of the hopper stability sweep")
    p.add_argument("--out", type=Path, default=ROOT / "benchmark" / "results")
    args = p.parse_args()
    rows = []
    for env_id in ENVS:
        try:
            rate = step_rate(env_id, args.steps)
        except (gym.error.Error, ImportError) as e:  # MuJoCo not installed
            print(f"{env_id}: skipped ({type(e).__name__}: {str(e).splitlines()[0][:80]})")
            continue
        rows.append({"env": env_id, "steps_per_s": round(rate)})
        print(f"{env_id:<26} {rate:9.0f} steps/s", flush=True)
    rates = {r["env"]: r["steps_per_s"] for r in rows}
    if "Hopper-v5" in rates:
        print(f"our hopper / MuJoCo Hopper-v5: {rates['RelayHopper-v0'] / rates['Hopper-v5']:.2f}x")
    result = {"date": time.strftime("%Y-%m-%d"), "steps": args.steps, "rates": rows}
    if args.stability:
        result["hopper_stability"] = stability(args.stability)
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "env_speed.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["env", "steps_per_s"])
        w.writeheader()
        w.writerows(rows)
    (args.out / "env_speed.json").write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
