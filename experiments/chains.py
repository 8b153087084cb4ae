"""Alg. 2's chains one by one (paper, Sec. 5 and Appendix A): each chain's strategy of a graph
that `python relay.py TASK --chains N [--no-merge]` learned, executed from the original rho.

    python experiments/chains.py TASK DIR [--seed N] [--episodes N]

For a merged chain this is "the second chain after the junction": its own nodes and edges and
the nodes below the node it merged into. Prints a line per chain (entries, samples, success
from rho, mean return, the node execution started at and, for the cartpole, the side the pole
was caught from) and writes DIR/chains.json.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # `import relay` from any working directory
import relay  # noqa: E402
import run_folder  # noqa: E402  (the arguments and loading shared with the other run-folder scripts)
from relay import Node, RelayError, Task  # noqa: E402


def cartpole_side(obs: np.ndarray) -> str:
    """The side the pole is caught from: sin theta where it last came within 45 deg of upright
    (theta > 0 leans the pole towards -x, "left")."""
    up = obs[:, 1] > math.cos(math.pi / 4)
    entries = np.flatnonzero(up[1:] & ~up[:-1]) + 1
    if not len(entries):
        return "upright throughout" if up.all() else "never up"
    return "left" if obs[entries[-1], 2] > 0 else "right"


DIRECTIONS = {"cartpole": cartpole_side}  # which way an episode (T+1, obs_dim) went, by task name


def chain_entries(graph: list[Node], i: int) -> list[int]:
    """The graph entries of chain i's strategy: its own nodes and edges and, if it merged into
    node N~ of an earlier chain, the nodes below N~ (whose path to a root passes through it):
    from rho they bring the state to N~, where chain i takes its merge edge (not N~'s own)."""
    own = [j for j, n in enumerate(graph) if n.chain == i]
    junctions = {graph[j].edge_of for j in own if graph[j].edge_of is not None}

    def below(j):
        p = graph[j].parent
        return p is not None and (p in junctions or below(p))
    return sorted(set(own) | {j for j, n in enumerate(graph) if n.chain != i and n.edge_of is None and below(j)})


def chain_summary(task: Task, graph: list[Node], ev_seed: int, n: int | None = None) -> list[dict]:
    """Each chain's strategy (`chain_entries`) executed from rho, starting at the highest V among its
    entries: success, mean return, samples, the start node's counts and DIRECTIONS' counts."""
    rows, direction = [], DIRECTIONS.get(task.name)
    for i in sorted({g.chain for g in graph}):
        among = chain_entries(graph, i)
        ev = relay.evaluate(task, graph, ev_seed, n, among=among)
        own = [j for j in among if graph[j].chain == i]
        merge = next((j for j in own if graph[j].edge_of is not None), None)
        counts = lambda xs: {str(x): int(c) for x, c in zip(*np.unique(xs, return_counts=True))}  # noqa: E731
        rows.append({"chain": i, "entries": among, "samples": int(sum(graph[j].samples for j in own)),
                     "merged_into": None if merge is None else graph[merge].edge_of,
                     "success_rate": float(ev.success.mean()), "mean_return": float(ev.returns.mean()),
                     "started_at": counts([int(a[0]) for a in ev.active]),
                     "direction": None if direction is None else counts([direction(o) for o in ev.obs])})
    return rows


def main(argv=None) -> int:
    p = run_folder.parser("chains.py", "Alg. 2's chains of a run folder, each executed from rho.",
                          "a run folder of relay.py TASK --chains N", episodes_help="rollouts per chain")
    args = p.parse_args(argv)
    try:
        task, graph = run_folder.open_run(args)
        rows = chain_summary(task, graph, args.seed + 7, args.episodes)
    except RelayError as e:
        print(f"chains.py: error: {e}", file=sys.stderr)
        return 2
    for c in rows:
        print(f"chain {c['chain']}: entries {c['entries']}, {c['samples']:,d} samples"
              + ("" if c["merged_into"] is None else f", merged into node {c['merged_into']}")
              + f"; from rho: success {100 * c['success_rate']:.0f}%, mean return {c['mean_return']:.1f}, started at "
              + ", ".join(f"node {k} {v}x" for k, v in c["started_at"].items())
              + ("" if not c["direction"] else "; caught from " + ", ".join(f"{k} {v}x" for k, v in
                                                                           c["direction"].items())))
    (args.dir / "chains.json").write_text(json.dumps(rows, indent=1))
    print(f"{args.dir / 'chains.json'} written")
    return 0


if __name__ == "__main__":
    sys.exit(main())
