"""The humanoid (relay.humanoid_task's Task, as experiments/humanoid_lock.py:passive_arms) with node 1
started where node 0 leaves its own zone under the real physics, in place of standing with the arms
anywhere:

    python experiments/humanoid_exits.py --out runs/NAME --seed N     # node 0, the fit, node 1, the summary
    python experiments/humanoid_exits.py --out runs/NAME --seed N     # again: resumes from what is saved

Node 0 trains as in `python relay.py humanoid` (MANUAL subtask 0). Then it runs alone, under the
real physics, from 200 starts of rho; in each episode the first state outside its zone
{V_0 > V-bar_0, within the trust region} (relay.in_zone) is kept, and rho_1 = N(mean, std^2) of those
states, each std at least rho_0's. Node 1 trains from rho_1 under the real physics and relays to node
0 (MANUAL subtask 1); execution as the humanoid's (non-parent switching). The paper's node 1 "brings
the humanoid back to the sagittal plane when it starts to deviate" (Sec. 5): this puts node 1's starts
where node 0 does deviate, where standing with the arms disturbed puts them where node 0 rarely is.
The fit is written to DIR/exits.npz. The robots' observation is their state without x (x = 0).
"""
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # `import relay` from any working directory
sys.path.insert(0, str(Path(__file__).resolve().parent))
import humanoid_lock  # noqa: E402
import relay  # noqa: E402


def zone_exits(task: relay.Task, node: relay.Node, n: int = 200, seed: int = 123) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) of the first state outside node's zone in each of n rollouts of it alone from rho
    (task.make_env(): the real physics); std at least sigma_rho0."""
    starts = task.sample_states(task.mu_rho, task.sigma_rho, n, np.random.default_rng(seed))
    ro = relay.execute(task, [dataclasses.replace(node, parent=None)], starts, seed)
    exits = []
    for o in ro.obs:
        out = np.flatnonzero(~relay.in_zone(task, node, o)[0][1:]) + 1
        if len(out):
            exits.append(np.r_[0.0, o[out[0]]])  # state [x, obs]
    if not exits:
        raise relay.RelayError("node 0 never left its zone: there is nowhere to start node 1")
    exits = np.array(exits)
    sigma = np.maximum(exits.std(0), task.sigma_rho0)
    sigma[0] = 0.0
    print(f"node 0 left its zone in {len(exits)} of {n} rollouts; rho_1 fitted there")
    return exits.mean(0), sigma


def main(argv=None) -> int:
    p = relay._Parser(prog="humanoid_exits.py", description="The humanoid with node 1 started where node 0 leaves "
                      "its zone under the real physics.")
    p.add_argument("--out", type=Path, required=True, help="run folder")
    p.add_argument("--seed", type=relay._count("--seed"), default=0, help="random seed (default 0)")
    args = p.parse_args(argv)
    task, fit = humanoid_lock.passive_arms(), args.out / "exits.npz"
    try:
        if not fit.exists():  # node 0 (resumed if saved), then the fit
            graph = relay.learn_relay_networks(task, args.out, args.seed, resume=True, max_nodes=1)
            mu, sigma = zone_exits(task, graph[0])
            np.savez(fit, mu=mu, sigma=sigma)
        d = np.load(fit)
        task.subtasks[1].mu, task.subtasks[1].sigma = d["mu"], d["sigma"]
        graph = relay.learn_relay_networks(task, args.out, args.seed, resume=True)
        s = relay.summary(task, graph, relay.evaluate(task, graph, args.seed + 7), args.seed, None)
        relay.write_atomic(args.out / "summary.json", json.dumps(s, indent=1))
        relay.print_summary(s)
        return 0
    except relay.RelayError as e:
        print(f"humanoid_exits.py: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
