"""Where a trained graph fails: its rollouts from rho, split by outcome, with the hand-overs.

    python experiments/failures.py TASK DIR [--seed N] [--episodes N] [--v-bar K=V ...] [--start-node K]
                                            [--own-rho] [--replay K [--copies N]] [--sampled]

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
chain does from rho. --replay K runs node K's chain again from the state where node K took control
in each episode, and from --copies N more drawn around it with rho's std (`replay_report`): a handed
state from which some copies succeed and others fail has an outcome that no V_K can predict.
--own-rho (with --start-node K) draws the starts from node K's own rho_K, as its checks in training do: how
well the policy that node K kept does there, on more rollouts than a check has.
--sampled draws every action from its policy's Gaussian, as PPO trained it, instead of taking the mean
(relay.execute's rule). Writes DIR/failures.json (without --v-bar, --start-node, --own-rho and --sampled).
"""
import dataclasses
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


class Sampled:
    """A node's agent whose actions are drawn from its Gaussian policy (generator-seeded), not its mean."""

    def __init__(self, agent):
        self.agent = agent

    def act(self, obs, deterministic=True, generator=None):
        return self.agent.act(obs, False, generator)

    def __getattr__(self, name):
        return getattr(self.agent, name)


def outcome(ro: relay.Rollouts) -> np.ndarray:
    """(B,) "succeeded", "ended by T" (a failure condition ended it) or "judged" (ran on, the success rule said no)."""
    return np.where(ro.success, "succeeded", np.where(ro.failed, "ended by T", "judged"))


def failure_report(task: relay.Task, graph: list, seed: int, n: int, start_node: int | None = None,
                   replay: int | None = None, copies: int = 8) -> dict:
    """The graph from rho (`n` starts, seed `seed`; as relay.evaluate, or all at `start_node`): the node in control
    after the first hand-overs, failures by the node in control at the end, and per node the quartiles of V_k
    where it took control and the median steps it kept it, failed and successful apart; with `replay` = K,
    `replay_report` of node K on the same rollouts."""
    ro = relay.evaluate(task, graph, seed, n, start_node=start_node, states=replay is not None)
    ok = ro.success
    report = {"episodes": len(ok), "success_rate": float(ok.mean()), "start_node": start_node,
              "first_in_control": np.bincount([int(a[0]) for a in ro.active], minlength=len(graph)).tolist(),
              "failed_under": np.bincount([int(ro.active[i][-1]) for i in np.flatnonzero(~ok)],
                                          minlength=len(graph)).tolist(), "nodes": [],
              "outcomes": {o: int(c) for o, c in zip(*np.unique(outcome(ro), return_counts=True))}}
    for k, node in enumerate(graph):
        row = {"node": k, "v_bar": node.v_bar}
        for name, sel in (("failed", ~ok), ("succeeded", ok)):
            got = [(i, h) for i in np.flatnonzero(sel) if (h := handed_to(ro, i, k)) is not None]
            v = np.array([relay.value(node, ro.obs[i][t:t + 1])[0] for i, (t, _) in got])
            row[name] = {"episodes": len(got), "v_quartiles": np.percentile(v, [25, 50, 75]).tolist() if got else None,
                         "median_steps": float(np.median([s for _, (_, s) in got])) if got else None}
        report["nodes"].append(row)
    if replay is not None:
        report["replay"] = replay_report(task, graph, ro, replay, copies, seed)
    return report


def replay_report(task: relay.Task, graph: list, ro: relay.Rollouts, k: int, copies: int, seed: int) -> dict:
    """For each episode of `ro` (rollouts with their states) in which node k took control, node k's chain
    again from the state it took control in, and from `copies` states drawn around it with rho's std.
    Each replay is judged joined to the episode before the hand-over, cut at the env's step limit. Per
    outcome of the original episode: how often the plain replay repeats it (the physics rebuilt from a
    state), the mean success of the copies, and how many handed states have copies that both succeed and fail."""
    env = task.make_env()
    limit = getattr(env.spec, "max_episode_steps", None)  # None: no step limit
    env.close()
    handed = [(i, int(np.argmax(a == k))) for i, a in enumerate(ro.active) if (a == k).any()]
    if handed and ro.states[handed[0][0]][0] is None:
        raise RelayError("--replay needs the env's state (env.unwrapped.state) to start from")
    rng, again = np.random.default_rng(seed + 1), []
    for i, t in handed:
        s = ro.states[i][t]
        again.append(np.vstack([s[None], task.sample_states(s, task.sigma_rho, copies, rng)]))
    rep = relay.execute(task, graph, np.concatenate(again), seed, start_node=k) if handed else None
    ok = np.zeros((len(handed), copies + 1), bool)
    for j, (i, t) in enumerate(handed):
        for c in range(copies + 1):
            o, f = rep.obs[j * (copies + 1) + c], rep.failed[j * (copies + 1) + c]
            joined = np.vstack([ro.obs[i][:t], o])[:None if limit is None else limit + 1]
            ok[j, c] = task.success(joined, bool(f) and (limit is None or t + len(o) - 1 <= limit))
    report = {"node": k, "copies": copies, "sigma": task.sigma_rho.tolist(), "groups": {}}
    kinds = outcome(ro)[[i for i, _ in handed]]
    for name in ("succeeded", "ended by T", "judged"):
        m = kinds == name
        if m.any():
            rate = ok[m, 1:].mean(1)
            report["groups"][name] = {"episodes": int(m.sum()), "plain_replay_repeats": float(np.mean(
                ok[m, 0] == (name == "succeeded"))), "copies_success": float(rate.mean()),
                "states_both_ways": int(((rate > 0) & (rate < 1)).sum())}
    return report


def main(argv=None) -> int:
    p = run_folder.parser("failures.py", "Where a run folder's graph fails from rho, and from what V.")
    p.add_argument("--v-bar", action="append", default=[], metavar="K=V", help="set node K's threshold to V")
    p.add_argument("--start-node", type=int, metavar="K", help="start every rollout at node K (default: highest V)")
    p.add_argument("--replay", type=int, metavar="K", help="replay node K's chain from the states it took control in")
    p.add_argument("--copies", type=relay._count("--copies"), default=8, help="--replay: copies around each state")
    p.add_argument("--own-rho", action="store_true", help="with --start-node K: starts from node K's rho_K, not rho")
    p.add_argument("--sampled", action="store_true", help="actions drawn from each policy's Gaussian, not its mean")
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
        for name, k in (("--start-node", args.start_node), ("--replay", args.replay)):
            if k is not None and not 0 <= k < len(graph):
                raise RelayError(f"{name} wants a node of the graph (0-{len(graph) - 1}), got {k}")
        if args.own_rho:  # node K's rho_K in place of rho
            if args.start_node is None:
                raise RelayError("--own-rho draws the starts from node K's rho_K: give --start-node K")
            task = dataclasses.replace(task, mu_rho=graph[args.start_node].mu, sigma_rho=graph[args.start_node].sigma)
        if args.sampled:
            graph = [dataclasses.replace(node, agent=Sampled(node.agent)) for node in graph]
        r = failure_report(task, graph, args.seed + 7, args.episodes, args.start_node, args.replay, args.copies)
    except RelayError as e:
        print(f"failures.py: error: {e}", file=sys.stderr)
        return 2
    rho = f"rho_{args.start_node}" if args.own_rho else "rho"
    print(f"success from {rho} {100 * r['success_rate']:.0f}% over {r['episodes']} rollouts; failed episodes ended "
          "under " + ", ".join(f"node {k} {c}x" for k, c in enumerate(r["failed_under"]) if c) + "; in control "
          "after the first hand-overs: " + ", ".join(f"node {k} {c}x" for k, c in enumerate(r["first_in_control"]) if c)
          + "; outcomes: " + ", ".join(f"{o} {c}" for o, c in r["outcomes"].items()))
    for row in r["nodes"]:
        print(f"node {row['node']} (V-bar {row['v_bar']:.1f}) handed control: " + "; ".join(
            f"{name} {d['episodes']} episodes, V there " + ("-" if d["v_quartiles"] is None else "/".join(
                f"{v:.6g}" for v in d["v_quartiles"])) + " (quartiles), kept control "
            f"{d['median_steps']} steps (median)" for name, d in (("failed", row["failed"]),
                                                                   ("succeeded", row["succeeded"]))))
    if "replay" in r:
        rp = r["replay"]
        if not rp["groups"]:
            print(f"replay: node {rp['node']} took control in none of these episodes")
        for name, d in rp["groups"].items():
            print(f"replayed from where node {rp['node']} took control, {name} episodes ({d['episodes']}): the plain "
                  f"replay repeats the outcome {100 * d['plain_replay_repeats']:.0f}%, its {rp['copies']} copies "
                  f"around each state succeed {100 * d['copies_success']:.0f}%, {d['states_both_ways']} states "
                  "both ways")
    if not args.v_bar and args.start_node is None and not args.sampled:  # --own-rho needs --start-node
        (args.dir / "failures.json").write_text(json.dumps(r, indent=1))
        print(f"{args.dir / 'failures.json'} written")
    return 0


if __name__ == "__main__":
    sys.exit(main())
