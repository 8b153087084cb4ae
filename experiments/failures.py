"""Where a trained graph fails: its rollouts from rho, split by outcome, with the hand-overs.

    python experiments/failures.py TASK DIR [--seed N] [--episodes N] [--v-bar K=V ...] [--start-node K]

For the graph saved in DIR (relay.py's run folder), the same fresh starts from the original rho
as `relay.py --evaluate DIR` (seed N + 7). It prints which node was in control at each failed
episode's end, and for every node that is handed control, the value V_k at the state it was
handed (its first step in control) and how long it then kept control, for the failed and the
successful episodes apart. A node whose failures start at the same V_k as its successes fails
from states its threshold V-bar_k cannot tell apart (Alg. 3's classifier), so a better threshold
would not help there; a node whose failures start at lower V_k would be helped by a higher one.
--v-bar K=V runs the same graph with node K's threshold set to V: what a stricter (or looser)
hand-over to node K does with the same policies. --start-node K starts every rollout at node K instead
of the node of highest V (the paper's rule; hand-overs to parents as always): what each start node's
chain does from rho. Writes DIR/failures.json (without --v-bar and --start-node).
"""
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # `import relay` from any working directory
import relay  # noqa: E402
import run_folder  # noqa: E402  (the arguments and loading shared with the other run-folder scripts)
from relay import RelayError  # noqa: E402


def handed_to(ro: relay.Rollouts, i: int, k: int):
    """(V_k's step index, steps in control) of node k's first stretch in episode i, or None if never in control."""
    t = np.flatnonzero(ro.active[i] == k)
    if not len(t):
        return None
    out = np.flatnonzero(ro.active[i][t[0]:] != k)
    return int(t[0]), int(out[0]) if len(out) else len(ro.active[i]) - 1 - int(t[0])


def failure_report(task: relay.Task, graph: list, seed: int, n: int, start_node: int | None = None) -> dict:
    """The graph from rho (`n` starts, seed `seed`; as relay.evaluate, or all at `start_node`): the node in control
    after the first hand-overs, failures by the node in control at the end, and per node the quartiles of V_k
    where it took control and the median steps it kept it, failed and successful apart."""
    ro = relay.evaluate(task, graph, seed, n, start_node=start_node)
    ok = ro.success
    report = {"episodes": len(ok), "success_rate": float(ok.mean()), "start_node": start_node,
              "first_in_control": np.bincount([int(a[0]) for a in ro.active], minlength=len(graph)).tolist(),
              "failed_under": np.bincount([int(ro.active[i][-1]) for i in np.flatnonzero(~ok)],
                                          minlength=len(graph)).tolist(), "nodes": []}
    for k, node in enumerate(graph):
        row = {"node": k, "v_bar": node.v_bar}
        for name, sel in (("failed", ~ok), ("succeeded", ok)):
            got = [(i, h) for i in np.flatnonzero(sel) if (h := handed_to(ro, i, k)) is not None]
            v = np.array([relay.value(node, ro.obs[i][t:t + 1])[0] for i, (t, _) in got])
            row[name] = {"episodes": len(got), "v_quartiles": np.percentile(v, [25, 50, 75]).tolist() if got else None,
                         "median_steps": float(np.median([s for _, (_, s) in got])) if got else None}
        report["nodes"].append(row)
    return report


def main(argv=None) -> int:
    p = run_folder.parser("failures.py", "Where a run folder's graph fails from rho, and from what V.")
    p.add_argument("--v-bar", action="append", default=[], metavar="K=V", help="set node K's threshold to V")
    p.add_argument("--start-node", type=int, metavar="K", help="start every rollout at node K (default: highest V)")
    args = p.parse_args(argv)
    try:
        task, graph = run_folder.open_run(args)
        for item in args.v_bar:
            k, _, v = item.partition("=")
            try:
                v = float(v)
            except ValueError:
                v = np.nan
            if not (k.isdecimal() and int(k) < len(graph) and np.isfinite(v)):
                raise RelayError(f"--v-bar wants K=V with K a node of the graph (0-{len(graph) - 1}) and V a finite "
                                 f"number, got {item!r}")
            graph[int(k)].v_bar = v
        if args.start_node is not None and not 0 <= args.start_node < len(graph):
            raise RelayError(f"--start-node wants a node of the graph (0-{len(graph) - 1}), got {args.start_node}")
        r = failure_report(task, graph, args.seed + 7, args.episodes, args.start_node)
    except RelayError as e:
        print(f"failures.py: error: {e}", file=sys.stderr)
        return 2
    print(f"success from rho {100 * r['success_rate']:.0f}% over {r['episodes']} rollouts; failed episodes ended "
          "under " + ", ".join(f"node {k} {c}x" for k, c in enumerate(r["failed_under"]) if c) + "; in control "
          "after the first hand-overs: " + ", ".join(f"node {k} {c}x" for k, c in enumerate(r["first_in_control"]) if c))
    for row in r["nodes"]:
        print(f"node {row['node']} (V-bar {row['v_bar']:.1f}) handed control: " + "; ".join(
            f"{name} {d['episodes']} episodes, V there " + ("-" if d["v_quartiles"] is None else "/".join(
                f"{v:.6g}" for v in d["v_quartiles"])) + " (quartiles), kept control "
            f"{d['median_steps']} steps (median)" for name, d in (("failed", row["failed"]),
                                                                   ("succeeded", row["succeeded"]))))
    if not args.v_bar and args.start_node is None:
        (args.dir / "failures.json").write_text(json.dumps(r, indent=1))
        print(f"{args.dir / 'failures.json'} written")
    return 0


if __name__ == "__main__":
    sys.exit(main())
