"""Humanoid walks (Appendix B.5) in MANUAL mode with a joint constraint that the free robot
can return to: the planar-humanoid probes that relay.humanoid_task's lateral lean
(envs.LateralHumanoid) replaced, and a report of any run folder of theirs or of
relay.humanoid_task's (--task humanoid): the graph, each node alone, who is in control, and
whether node 0's zone holds its own gait:

    python relay.py experiments/humanoid_lock.py --out runs/NAME --seed N      # train (the relay.py CLI)
    python experiments/humanoid_lock.py runs/NAME [--seed N]                    # the graph, node 0, node 1 alone
    python experiments/humanoid_lock.py runs/NAME --task humanoid [--seed N]    # a `python relay.py humanoid` run
    python relay.py experiments/humanoid_lock.py:arms --out runs/NAME --seed N # only the arms narrowed
    python experiments/humanoid_lock.py runs/NAME --task arms [--seed N]
    python relay.py experiments/humanoid_lock.py:passive_arms --out runs/NAME --seed N  # humanoid, node 1 standing
    python experiments/humanoid_lock.py runs/NAME --task passive_arms [--seed N]
    python relay.py experiments/humanoid_lock.py:arms_out --out runs/NAME --seed N      # from the arms anywhere

Subtask 0 (the root) learns to walk with the hinges in LOCK narrowed to a range
(envs.PlanarHumanoid's `lock` option; node 0 still outputs their torques, which `lock_cost`
charges: unpowered there, they do not swing the joints once the range is lifted). Inside the range
the physics is the unconstrained robot's, so node 0's policy works under the real physics as
long as those joints stay inside it. Subtask 1 (parent 0) learns under the real physics, from
standing with the narrowed joints disturbed out of their range, to bring them back in while
staying up and relay to node 0's good zone. Execution: unconstrained physics,
non-parent switching (task.switching = "any").

Why a range and not a hinge locked at one angle (lo == hi, which `lock` also takes): a locked
hinge has q_dot ~ 0 in all of node 0's data, so node 0's observation normaliser divides that
entry by ~0.05 rad/s; under the real physics a joint moving at 1 rad/s is then ~20 std out, past
the trust test of node 0's zone (relay.TRUST_Z = 4) and clipped (obs_clip 10) at its policy's
input, so node 1 could never hand over and node 0 would see noise.
"""
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # `import relay` from any working directory
import envs  # noqa: E402
import relay  # noqa: E402

# the narrowed hinges (rad, counter-clockwise child minus parent): the knees nearly straight, the
# arms near hanging; see the module docstring
LOCK = {"right_shin": (-0.5, 0.0), "left_shin": (-0.5, 0.0),
        "right_upper_arm": (-0.2, 0.2), "left_upper_arm": (-0.2, 0.2),
        "right_forearm": (0.0, 0.2), "left_forearm": (0.0, 0.2)}
# the arms alone: a walking gait does not need them, so node 0 has no stop to lean on that it uses
# for walking, and under the real physics they are the coordinates node 1 brings back
ARMS = {name: r for name, r in LOCK.items() if "arm" in name}


def lock_task(lock=LOCK, root_steps: int = 1_500_000, node_steps: int = 1_500_000, q_sigma: float = 0.5,
              q_dot_sigma: float = 2.0, **overrides) -> relay.Task:
    """The MANUAL humanoid with `lock` (envs.PlanarHumanoid's option) on for node 0 only; node 1
    starts from rho_0 with the locked hinges' angle and velocity std raised to q_sigma, q_dot_sigma."""
    cls = envs.PlanarHumanoid
    task = relay.robot_task("humanoid-lock", "RelayPlanarHumanoid-v0", cls, "standing", switching="any",
                            mode="manual", root_steps=root_steps, node_steps=node_steps, success_target=0.9,
                            **overrides)
    n = len(cls.links) - 1
    locked = sorted(cls.lock_ranges(lock))
    disturbed = task.sigma_rho0.copy()
    disturbed[[3 + j for j in locked]] = q_sigma
    disturbed[[6 + n + j for j in locked]] = q_dot_sigma
    task.subtasks = [relay.Subtask(task.mu_rho0, task.sigma_rho0, None, {"lock": dict(lock)}),
                     relay.Subtask(task.mu_rho0, disturbed, 0, {})]
    return task


def task() -> relay.Task:
    return lock_task()


def arms() -> relay.Task:
    return lock_task(ARMS)


def passive_arms(lock_cost: float = 2.0) -> relay.Task:
    """`arms` with node 0's arm commands costing it lock_cost a^2 each, so that under the real physics node 0
    leaves them hanging, where `arms`' node 0 swings them with torques it never needed."""
    task = lock_task(ARMS)
    task.subtasks[0] = relay.Subtask(task.mu_rho0, task.sigma_rho0, None, {"lock": dict(ARMS), "lock_cost": lock_cost})
    return task


def arms_out() -> relay.Task:
    """`passive_arms` from a rho that needs node 1: standing with the arms anywhere (their angle and
    velocity std q_sigma, q_dot_sigma as node 1's rho_1), outside the range node 0 trained in."""
    task = passive_arms()
    task.mu_rho, task.sigma_rho = task.subtasks[1].mu.copy(), task.subtasks[1].sigma.copy()
    return task


def alone(folder: Path, seed: int = 0, n: int = 100, name: str = "task") -> None:
    """The graph saved in `folder`, and each node alone (re-parented to no parent, so nothing
    hands over), from the fresh starts relay.py's summary uses (seed + 7), under the real physics."""
    t = {"task": task, "arms": arms, "passive_arms": passive_arms, "arms_out": arms_out,
         "humanoid": relay.humanoid_task}[name]()
    graph = relay.load_graph(t, Path(folder))
    lean = isinstance(t.make_env().unwrapped, envs.LateralHumanoid)  # relay.humanoid_task's: phi is obs[:, -2]
    ev = relay.evaluate(t, graph, seed + 7, n)
    rows = [("graph", ev)] + [(f"node {k} alone", relay.execute(t, [dataclasses.replace(node, parent=None)],
                                                                ev.starts, seed + 7)) for k, node in enumerate(graph)]
    for name, ro in rows:
        m = {f"mean_{k}": float(np.mean([fn(o) for o in ro.obs])) for k, fn in t.measures.items()}
        control = ""
        if name == "graph":
            acting = [a[:-1] for a in ro.active]  # a[t]: the node that acts at step t
            switches = [np.count_nonzero(np.diff(a)) for a in acting]
            control = (f", nodes other than 0 in control {100 * np.mean(np.concatenate(acting) != 0):.0f}% of steps, "
                       f"control switched {np.mean(switches):.1f} times per episode (most {max(switches)})")
        sideways = (f", {sum(np.abs(o[:, -2]).max() >= envs.LateralHumanoid.phi_max for o in ro.obs)} fall sideways"
                    if lean else "")
        print(f"{name:>12}: success {100 * ro.success.mean():3.0f}%, mean return {ro.returns.mean():7.1f}, "
              f"mean time up {m['mean_time_up']:.2f} s, mean distance {m['mean_distance']:.2f} m" + sideways + control)
    zones(t, graph, ev, seed)


def zones(t: relay.Task, graph: list, ev: relay.Rollouts, seed: int) -> None:
    """Node 0's zone against its own gait: node 0 alone in its own env (a MANUAL subtask's) from rho_0 (10 rollouts,
    past their first 50 steps), V_0 inside its zone how often; and in the graph's rollouts `ev`, how many steps node 0
    keeps control after each hand-over to it, and why it leaves: V_0 <= V-bar_0, or the trust region or T_0 alone."""
    n0 = dataclasses.replace(graph[0], parent=None)
    own = relay.execute(t, [n0], t.sample_states(n0.mu, n0.sigma, 10, np.random.default_rng(seed)), seed,
                        env_kwargs=n0.env_kwargs)
    zone, v = relay.in_zone(t, n0, np.concatenate([o[50:] for o in own.obs]))
    held, by_v = [], []
    for o, a in zip(ev.obs, ev.active):
        for s in np.flatnonzero((a[:-1] != 0) & (a[1:] == 0)) + 1:  # control enters node 0 at step s
            left = np.flatnonzero(a[s:] != 0)
            held.append(int(left[0]) if len(left) else len(a) - s)
            if len(left):
                by_v.append(relay.value(n0, o[s + left[0]:s + left[0] + 1])[0] <= n0.v_bar)
    print(f"node 0 in its own env {n0.env_kwargs}: {100 * zone.mean():.0f}% of its steps in its zone (V_0 a median "
          f"{np.median(v) / n0.v_bar:.2f} of V-bar_0 {n0.v_bar:.1f})" + (
              f"; in the graph it keeps control a median {np.median(held):.1f} steps after a hand-over ({len(held)}), "
              f"and leaves by V_0 <= V-bar_0 in {100 * np.mean(by_v):.0f}%, else by the trust region or T_0" if held else ""))


def main(argv=None) -> int:
    p = relay._Parser(prog="humanoid_lock.py", description="A run folder of this task under the real physics: "
                      "the graph, and each node alone, from the same 100 starts.")
    p.add_argument("dir", type=Path, help="a run folder of python relay.py experiments/humanoid_lock.py")
    p.add_argument("--seed", type=relay._count("--seed"), default=0, help="the run's seed (default 0)")
    p.add_argument("--task", choices=["task", "arms", "passive_arms", "arms_out", "humanoid"], default="task",
                   help="the Task the run trained (default task; humanoid: python relay.py humanoid)")
    args = p.parse_args(argv)
    try:
        alone(args.dir, args.seed, name=args.task)
    except relay.RelayError as e:
        print(f"humanoid_lock.py: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
