"""The paper's experiments (Sec. 5, Fig. 3 and 4) beside the method: the baselines ONE, NR
and CL, testing curves, the alpha and size sweeps, the confusion matrices.

    python experiments/baselines.py compare TASK [--seeds N] [--methods AUTO,MANUAL,ONE,NR,CL]
    python experiments/baselines.py alpha TASK [--seeds N] [--alphas 0,1,10,30,100]
    python experiments/baselines.py size TASK [--seeds N] [--fractions 0.5,1,1.5]
    python experiments/baselines.py confusion TASK [--seeds N]
    ... [--workers N | --ray [ADDRESS]]     seeds as parallel jobs (experiments/seeds.py's runner)

ONE: one PPO policy on the original task with AUTO's samples and as many hidden neurons as
AUTO's graph. NR: AUTO's rho_k and budgets, no relay bonus, no hand-over, executed by the
"max" rule. CL: one policy trained on AUTO's rho_0 .. rho_K in order. Every method spends
the samples of every node AUTO trained. Finished runs are reused: an interrupted command
continues where it stopped. With --workers N (or --ray) each seed is one job, the same command
with --seeds 1 --first-seed S, run by experiments/seeds.py's runner; the command then tabulates
the finished seeds as it would have after running them one by one.
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import json
import math
import os
import shutil
import sys
import time
import warnings
from pathlib import Path
from typing import Callable

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # render.py beside this file
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # `import relay` from any working directory
import relay  # noqa: E402
from relay import (TASKS, Node, RelayError, Task, _count, _Parser, best_split, configured, execute,  # noqa: E402
                   get_task, learn_relay_networks, load_graph, node_seed, rollout_node, save_graph, train_node, value)
from render import NODE_COLOURS, _pyplot  # noqa: E402


class TestingCurve:
    """A testing curve (paper Fig. 4): every `every` training samples, the current controller
    from a fixed set of seeded starts from the ORIGINAL rho: mean return and success rate.
    `exec_task`: the task whose execution rule runs the controller (NR's is "max")."""

    def __init__(self, task: Task, every: int, episodes: int, seed: int, exec_task: Task | None = None):
        self.exec_task, self.every, self.seed = exec_task or task, every, seed
        self.starts = task.sample_states(task.mu_rho, task.sigma_rho, episodes, np.random.default_rng(seed))
        self.rows: list[dict] = []
        self.next = every

    def watch(self, graph: list[Node], offset: int) -> Callable[[int], None]:
        """train_node's on_update while `graph` (the node in training included) is the
        controller and `offset` samples were spent before this node."""
        def on_update(samples: int):
            total = offset + samples
            if total >= self.next:
                ro = execute(self.exec_task, graph, self.starts, self.seed)
                self.rows.append({"samples": total, "mean_return": float(ro.returns.mean()),
                                  "success_rate": float(ro.success.mean())})
                while self.next <= total:
                    self.next += self.every
        return on_update


def full_budget(task: Task, t0: bool = False, hidden: tuple | None = None) -> Task:
    """The baselines' training task: every node trains its whole budget (a check never makes it done),
    a root under T_0 only if `t0`, with hidden sizes `hidden` (default the task's)."""
    return configured(task, node_success=math.inf, **({} if t0 else {"root_termination": None}),
                      ppo=dataclasses.replace(task.ppo, hidden=hidden or task.ppo.hidden))


def train_one(task: Task, samples: int, seed: int, log=print, hidden: tuple | None = None,
              curve: TestingCurve | None = None) -> list[Node]:
    """ONE: one PPO policy trained on the original task from rho (no T_0, no relay) with
    `samples` samples and hidden sizes `hidden`, as a one-node graph so `evaluate` runs it."""
    graph: list[Node] = []
    train_node(full_budget(task, hidden=hidden), graph, task.mu_rho, task.sigma_rho, None, node_seed(seed, 99), log,
               budget=samples, label="ONE", on_update=None if curve is None else curve.watch(graph, 0))
    return graph


def one_hidden(task: Task, graph: list[Node], fraction: float = 1.0) -> tuple:
    """ONE's hidden sizes: as many hidden neurons as all the graph's policies together
    (each layer K times as wide for K nodes of task.ppo.hidden), times `fraction`."""
    return tuple(max(1, round(h * len(graph) * fraction)) for h in task.ppo.hidden)


def train_nr(task: Task, auto: list[Node], seed: int, log=print, curve: TestingCurve | None = None) -> list[Node]:
    """NR: the rho_k and per-node sample budgets of every node AUTO trained (`auto`: also the
    nodes Alg. 1 did not hand out, so NR spends as many samples as AUTO), but no relay bonus
    and no hand-over termination: every policy tries the original task on its own (the root
    keeps T_0, as in AUTO). No edges; executed with the "max" rule (the highest V at every step)."""
    graph: list[Node] = []
    for k, node in enumerate(auto):
        offset = sum(n.samples for n in graph)
        train_node(full_budget(task, t0=k == 0), graph, node.mu, node.sigma, None, node_seed(seed, k), log,
                   budget=node.samples, label=f"NR {k}", on_update=None if curve is None else curve.watch(graph, offset))
    return graph


def train_cl(task: Task, auto: list[Node], seed: int, log=print, curve: TestingCurve | None = None) -> list[Node]:
    """CL: one policy trained on AUTO's rho_0, ..., rho_K in order (`auto`: every node AUTO
    trained, so CL spends as many samples as AUTO), each stage warm-started from the previous
    one with that node's sample budget (stage 0 under T_0, as AUTO's root)."""
    agent, offset, stage = None, 0, []
    for k, node in enumerate(auto):
        stage = []
        train_node(full_budget(task, t0=k == 0), stage, node.mu, node.sigma, None, node_seed(seed, 50 + k), log,
                   budget=node.samples, label=f"CL {k}", agent=agent,
                   on_update=None if curve is None else curve.watch(stage, offset))
        agent, offset = stage[0].agent, offset + stage[0].samples
    stage[0].samples = offset  # the final policy runs on the original task
    return stage


def _start_afresh(folder: Path) -> None:
    """An interrupted run left a graph in `folder` without its result: remove it, so the run
    starts again (its testing curve lived only in memory)."""
    if (folder / "graph.json").exists():
        for f in folder.iterdir():
            if f.is_dir():  # relay.hand_out's best/ and trained/
                shutil.rmtree(f)
            else:
                f.unlink()


def all_trained(task: Task, folder: Path, graph: list[Node]) -> list[Node]:
    """Every node AUTO trained: relay.hand_out's folder/trained where it handed out fewer, else `graph`."""
    return load_graph(task, folder / "trained") if (folder / "trained" / "graph.json").exists() else graph


METHODS = ("AUTO", "MANUAL", "ONE", "NR", "CL")


def compare(task: Task, out: Path, seeds: list[int], every: int, episodes: int, log=print,
            methods: tuple = METHODS, write: bool = True) -> dict | list:
    """Train every method for every seed, recording testing curves; write curves.csv,
    curves.png and summary.json to `out` (if `write`; else return the per-run results). A
    method finished earlier (its result.json in out/seedS/METHOD) is loaded, not retrained,
    so an interrupted comparison continues."""
    results = []
    for seed in seeds:
        auto = auto_trained = None  # AUTO's graph: the samples of all its nodes are what every method spends
        for method in methods:
            folder = out / f"seed{seed}" / method.lower()
            rfile = folder / "result.json"
            if rfile.exists():
                results.append(json.loads(rfile.read_text()))
                if method == "AUTO":
                    auto = load_graph(task, folder)
                    auto_trained = all_trained(task, folder, auto)
                continue
            if method in ("ONE", "NR", "CL") and auto is None:
                raise RelayError(f"{method} needs AUTO's graph for seed {seed}: include AUTO in the methods")
            log(f"=== {method}, seed {seed}")
            exec_task = task if method != "NR" else configured(task, switching="max")
            curve = TestingCurve(task, every, episodes, seed + 500, exec_task)
            t0 = time.perf_counter()
            if method in ("AUTO", "MANUAL"):
                _start_afresh(folder)
                with recording_confusion(100 if method == "AUTO" else 0) as matrices:
                    graph = learn_relay_networks(task, folder, seed, log=log, mode=method.lower(), curve=curve)
                trained = all_trained(task, folder, graph)
                if method == "AUTO":
                    auto, auto_trained = graph, trained
                    (folder / "confusion.json").write_text(json.dumps(matrices, indent=1))
            else:
                if method == "ONE":
                    graph = train_one(task, sum(n.samples for n in auto_trained), seed, log, one_hidden(task, auto),
                                      curve)
                elif method == "NR":
                    graph = train_nr(task, auto_trained, seed, log, curve)
                else:
                    graph = train_cl(task, auto_trained, seed, log, curve)
                trained = graph
                save_graph(task, graph, folder, seed)
            samples = int(sum(n.samples for n in trained))
            ev = execute(exec_task, graph, curve.starts, curve.seed)  # the curve's last point: the final controller
            if curve.rows and curve.rows[-1]["samples"] == samples:
                curve.rows.pop()
            curve.rows.append({"samples": samples, "mean_return": float(ev.returns.mean()),
                               "success_rate": float(ev.success.mean())})
            r = {"method": method, "seed": seed, "nodes": len(graph), "samples": curve.rows[-1]["samples"],
                 "hidden": list(graph[0].agent.hidden), "seconds": round(time.perf_counter() - t0, 1),
                 "final_success": curve.rows[-1]["success_rate"], "final_return": curve.rows[-1]["mean_return"],
                 "curve": curve.rows}
            rfile.write_text(json.dumps(r, indent=1))
            results.append(r)
            log(f"=== {method}, seed {seed}: success {100 * r['final_success']:.0f}%, return "
                f"{r['final_return']:.1f}, {r['samples']:,d} samples, {r['seconds']:.0f} s")
    return write_comparison(results, out, every, log) if write else results


def write_comparison(results: list[dict], out: Path, every: int, log=print) -> dict:
    """curves.csv (one row per curve point), summary.json and the printed table, curves.png."""
    out.mkdir(parents=True, exist_ok=True)
    lines = ["method,seed,samples,mean_return,success_rate"]
    for r in results:
        lines += [f"{r['method']},{r['seed']},{p['samples']},{p['mean_return']:.3f},{p['success_rate']:.4f}"
                  for p in r["curve"]]
    (out / "curves.csv").write_text("\n".join(lines) + "\n")
    table = {}
    for m in dict.fromkeys(r["method"] for r in results):
        rs = [r for r in results if r["method"] == m]
        table[m] = {k: [r[k] for r in rs] for k in ("seed", "nodes", "samples", "hidden", "seconds", "final_success",
                                                    "final_return")}
    (out / "summary.json").write_text(json.dumps(table, indent=1))
    log(f"\n{'method':<7} {'seeds':>5} {'nodes':>7} {'samples':>9} {'success from rho (per seed)':<30} "
        f"{'mean return (per seed)':<30}")
    for m, t in table.items():
        log(f"{m:<7} {len(t['seed']):>5} {np.mean(t['nodes']):>7.1f} {np.mean(t['samples']):>9,.0f} "
            f"{' '.join(f'{100 * s:.0f}%' for s in t['final_success']):<30} "
            f"{' '.join(f'{x:.0f}' for x in t['final_return']):<30}")
    if plot_curves(results, out / "curves.png", every):
        log(f"testing curves: {out / 'curves.png'}")
    return table


def plot_curves(results: list[dict], path: Path, every: int) -> bool:
    """Mean (line) and min-max over seeds (band) of each method's testing curve, on a common
    grid of `every` samples (each seed interpolated within its own range). False without matplotlib."""
    plt = _pyplot()
    if plt is None:
        return False
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for i, m in enumerate(dict.fromkeys(r["method"] for r in results)):
        rs = [r for r in results if r["method"] == m]
        top = max(p["samples"] for r in rs for p in r["curve"])
        grid = np.arange(every, top + every, every)
        for ax, key in zip(axes, ("mean_return", "success_rate")):
            ys = []
            for r in rs:
                x, y = [p["samples"] for p in r["curve"]], [p[key] for p in r["curve"]]
                ys.append(np.where((grid >= x[0]) & (grid <= x[-1]), np.interp(grid, x, y), np.nan))
            ys = np.array(ys)
            with warnings.catch_warnings():  # all-NaN columns (beyond every seed's range) stay NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                mean, lo, hi = np.nanmean(ys, 0), np.nanmin(ys, 0), np.nanmax(ys, 0)
            colour = np.array(NODE_COLOURS[i % len(NODE_COLOURS)]) / 255
            ax.plot(grid, mean, color=colour, label=f"{m} ({len(rs)} seeds)")
            ax.fill_between(grid, lo, hi, color=colour, alpha=0.2)
    axes[0].set_ylabel("mean return from rho")
    axes[1].set_ylabel("success rate from rho")
    for ax in axes:
        ax.set_xlabel("training samples")
        ax.ticklabel_format(axis="x", style="sci", scilimits=(3, 3))
    axes[1].legend(fontsize=8)
    fig.suptitle("testing curves: the controller so far on the original task (line: mean; band: min-max over seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def alpha_sweep(task: Task, out: Path, seeds: list[int], alphas: list[float], every: int, episodes: int,
                log=print, compare_out: Path | None = None) -> list[dict]:
    """Final testing return and success of AUTO for each alpha of Eq. 4 (alpha = 0: no bonus,
    but still the hand-over termination). alpha.csv, alpha.png. The task's own alpha is the
    comparison's AUTO run (same seed, same training), reused from `compare_out` if there."""
    rows = []
    for a in alphas:
        for seed in seeds:
            folder = out / f"alpha{a:g}" / f"seed{seed}"
            rfile = folder / "result.json"
            same = compare_out / f"seed{seed}" / "auto" / "result.json" if compare_out else None
            if a == task.alpha and same is not None and same.exists() and not rfile.exists():
                r = json.loads(same.read_text())
                folder.mkdir(parents=True, exist_ok=True)
                rfile.write_text(json.dumps({"alpha": a, "seed": seed, "nodes": r["nodes"], "samples": r["samples"],
                                             "final_return": r["final_return"], "final_success": r["final_success"],
                                             "curve": r["curve"], "from": str(same)}, indent=1))
            if not rfile.exists():
                log(f"=== alpha {a:g}, seed {seed}")
                _start_afresh(folder)
                curve = TestingCurve(task, every, episodes, seed + 500)
                root = compare_out / f"seed{seed}" / "auto" if compare_out else None
                resume = root is not None and (root / "graph.json").exists()
                if resume:  # alpha does not touch the root (it has no bonus): start from the comparison's
                    folder.mkdir(parents=True, exist_ok=True)
                    meta = json.loads((root / "graph.json").read_text())
                    meta["nodes"] = meta["nodes"][:1]
                    shutil.copy(root / "node_0.pt", folder / "node_0.pt")
                    (folder / "graph.json").write_text(json.dumps(meta))
                    curve.rows = [r for r in json.loads((root / "result.json").read_text())["curve"]
                                  if r["samples"] <= meta["nodes"][0]["samples"]]
                    curve.next = (curve.rows[-1]["samples"] // every + 1) * every if curve.rows else every
                learn_relay_networks(configured(task, alpha=a), folder, seed, log=log, curve=curve, resume=resume)
                graph = load_graph(task, folder)
                trained = all_trained(task, folder, graph)
                ev = execute(task, graph, curve.starts, curve.seed)
                rfile.write_text(json.dumps({"alpha": a, "seed": seed, "nodes": len(graph),
                                             "samples": int(sum(n.samples for n in trained)),
                                             "final_return": float(ev.returns.mean()),
                                             "final_success": float(ev.success.mean()), "curve": curve.rows}, indent=1))
            rows.append(json.loads(rfile.read_text()))
    _write_sweep(rows, out / "alpha.csv", out / "alpha.png", "alpha", "alpha of Eq. 4", log)
    return rows


def size_sweep(task: Task, out: Path, seeds: list[int], fractions: list[float], every: int, episodes: int,
               compare_out: Path, log=print) -> list[dict]:
    """ONE with fractions of the summed hidden neurons of AUTO's graph (AUTO from the
    comparison's folder, trained there if missing), same samples. size.csv, size.png."""
    rows = []
    for seed in seeds:
        compare(task, compare_out, [seed], every, episodes, log, methods=("AUTO",), write=False)
        auto = load_graph(task, compare_out / f"seed{seed}" / "auto")
        trained = all_trained(task, compare_out / f"seed{seed}" / "auto", auto)
        for f in fractions:
            folder = out / f"size{f:g}" / f"seed{seed}"
            rfile = folder / "result.json"
            if not rfile.exists():
                hidden = one_hidden(task, auto, f)
                log(f"=== ONE with hidden {hidden} ({100 * f:.0f}% of AUTO's neurons), seed {seed}")
                curve = TestingCurve(task, every, episodes, seed + 500)
                graph = train_one(task, sum(n.samples for n in trained), seed, log, hidden, curve)
                save_graph(task, graph, folder, seed)
                ev = execute(task, graph, curve.starts, curve.seed)
                rfile.write_text(json.dumps({"fraction": f, "hidden": list(hidden), "seed": seed,
                                             "samples": graph[0].samples, "final_return": float(ev.returns.mean()),
                                             "final_success": float(ev.success.mean()), "curve": curve.rows}, indent=1))
            rows.append(json.loads(rfile.read_text()))
    _write_sweep(rows, out / "size.csv", out / "size.png", "fraction", "ONE's hidden neurons / AUTO's", log)
    return rows


def _write_sweep(rows: list[dict], csv: Path, png: Path, key: str, label: str, log=print) -> None:
    cols = [key, "seed", "samples", "final_return", "final_success"]
    csv.write_text("\n".join([",".join(cols)] + [",".join(str(r[c]) for c in cols) for r in rows]) + "\n")
    log(f"\n{key:>9} {'seed':>4} {'samples':>9} {'final return':>12} {'success':>8}")
    for r in rows:
        log(f"{r[key]:>9g} {r['seed']:>4} {r['samples']:>9,d} {r['final_return']:>12.1f} {100 * r['final_success']:>7.0f}%")
    plt = _pyplot()
    if plt is None:
        return
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    xs = sorted({r[key] for r in rows})
    for ax, metric in zip(axes, ("final_return", "final_success")):
        for r in rows:
            ax.plot(xs.index(r[key]), r[metric], "o", color="grey", alpha=0.6)
        ax.plot(range(len(xs)), [np.mean([r[metric] for r in rows if r[key] == x]) for x in xs], "-", color="C0",
                label="mean over seeds")
        ax.set_xticks(range(len(xs)), [f"{x:g}" for x in xs])
        ax.set_xlabel(label)
        ax.set_ylabel(metric.replace("_", " ") + " from rho")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)
    log(f"{csv} and {png} written")


@contextlib.contextmanager
def recording_confusion(episodes: int):
    """Paper Fig. 3c/d while relay trains (episodes > 0): for every node k, "V_k(s) > V-bar_k" as a
    predictor of "the rollout from s is not ended by a failure condition", over `episodes` fresh
    single-node rollouts from 1.5 Sigma_k, with V_k before and after the additional value regression
    (each with its own Alg. 3 threshold, from the same labelled starts). relay.regression_data is
    wrapped to keep V_k's network just before the regression (train_node calls it for node k last),
    relay.train_node to compute the matrices when the node is done. Yields {k: {"before", "after"}}:
    rows predicted good/bad, columns not failed/failed."""
    matrices, kept = {}, {}
    data, train = relay.regression_data, relay.train_node

    def regression_data(task, graph, k, seed):
        if k == len(graph) - 1:
            kept["v"] = copy.deepcopy(graph[k].agent.v)
        return data(task, graph, k, seed)

    def train_node(task, graph, *args, **kwargs):
        node = train(task, graph, *args, **kwargs)
        k, th, seed = len(graph) - 1, node.alg3, (args[3] if len(args) > 3 else kwargs["seed"]) + 5
        starts = task.sample_states(node.mu, math.sqrt(1.5) * node.sigma, episodes, np.random.default_rng(seed))
        ro = rollout_node(task, graph, k, starts, seed)
        after_v, v_net = value(node, ro.start_obs), node.agent.v
        node.agent.v = kept["v"]  # V_k before the regression, for a moment
        try:
            before_v, before_th = value(node, ro.start_obs), value(node, th["start_obs"])
        finally:
            node.agent.v = v_net
        ok, matrices[k] = ~ro.failed, {}
        for name, v, v_bar in (("before", before_v, best_split(before_th, th["good"])), ("after", after_v, node.v_bar)):
            pred = v > v_bar
            m = [[int(np.sum(pred & ok)), int(np.sum(pred & ~ok))], [int(np.sum(~pred & ok)), int(np.sum(~pred & ~ok))]]
            matrices[k][name] = {"v_bar": float(v_bar), "matrix": m, "accuracy": float(np.mean(pred == ok))}
        return node

    if episodes:
        relay.regression_data, relay.train_node = regression_data, train_node
    try:
        yield matrices
    finally:
        relay.regression_data, relay.train_node = data, train


def confusion_report(task: Task, compare_out: Path, seeds: list[int], every: int, episodes: int,
                     out: Path, log=print) -> list[dict]:
    """Fig. 3c/d from the comparison's AUTO graphs (trained there if missing): per node, the
    confusion matrix of "V > V-bar" vs "not failed" before and after the value regression.
    confusion.csv, confusion.png (seed 0's nodes)."""
    rows = []
    for seed in seeds:
        compare(task, compare_out, [seed], every, episodes, log, methods=("AUTO",), write=False)
        matrices = json.loads((compare_out / f"seed{seed}" / "auto" / "confusion.json").read_text())
        for k in range(len(matrices)):
            for when in ("before", "after"):
                c = matrices[str(k)][when]
                (tp, fp), (fn, tn) = c["matrix"]
                rows.append({"seed": seed, "node": k, "when": when, "v_bar": c["v_bar"], "pred_good_ok": tp,
                             "pred_good_failed": fp, "pred_bad_ok": fn, "pred_bad_failed": tn,
                             "accuracy": c["accuracy"]})
    out.mkdir(parents=True, exist_ok=True)
    cols = list(rows[0])
    (out / "confusion.csv").write_text("\n".join([",".join(cols)] + [",".join(str(r[c]) for c in cols)
                                                                     for r in rows]) + "\n")
    log(f"\n{'seed':>4} {'node':>4} {'V':>6} {'pred good: ok/failed':>21} {'pred bad: ok/failed':>20} {'accuracy':>9}")
    for r in rows:
        log(f"{r['seed']:>4} {r['node']:>4} {r['when']:>6} {r['pred_good_ok']:>11}/{r['pred_good_failed']:<9} "
            f"{r['pred_bad_ok']:>10}/{r['pred_bad_failed']:<9} {100 * r['accuracy']:>8.0f}%")
    plt = _pyplot()
    if plt is None:
        return rows
    first = [r for r in rows if r["seed"] == seeds[0]]
    nodes = sorted({r["node"] for r in first})
    fig, axes = plt.subplots(2, len(nodes), figsize=(2.6 * len(nodes) + 1, 5), squeeze=False)
    for j, k in enumerate(nodes):
        for i, when in enumerate(("before", "after")):
            r = next(r for r in first if r["node"] == k and r["when"] == when)
            m = np.array([[r["pred_good_ok"], r["pred_good_failed"]], [r["pred_bad_ok"], r["pred_bad_failed"]]])
            ax = axes[i, j]
            ax.imshow(m, cmap="Blues", vmin=0, vmax=max(1, m.sum()))
            for (a, b), n in np.ndenumerate(m):
                ax.text(b, a, str(n), ha="center", va="center")
            ax.set_xticks([0, 1], ["not failed", "failed"])
            ax.set_yticks([0, 1], ["V > V-bar", "V <= V-bar"])
            ax.set_title(f"node {k}, {when} regression\naccuracy {100 * r['accuracy']:.0f}%", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "confusion.png", dpi=90)
    plt.close(fig)
    log(f"{out / 'confusion.csv'} and {out / 'confusion.png'} written")
    return rows


def run_seed_jobs(argv: list[str], args, seeds: list[int], out: Path) -> list[int]:
    """--workers N / --ray: the command once per seed (--seeds 1 --first-seed S, its log in
    out/seedS.log) as local processes or Ray tasks; the seeds whose job failed."""
    import seeds as runner  # experiments/seeds.py: the same runner as the seed sweeps
    own = {"--seeds", "--first-seed", "--out", "--workers", "--ray"}
    keep, skip = [], False
    for a in argv:  # the user's options, less the ones each job sets itself
        if skip and not a.startswith("-"):
            skip = False
            continue
        skip = a in own
        if not skip and a.split("=")[0] not in own:
            keep.append(a)
    keep[1] = runner.absolute_task(keep[1], TASKS)  # the jobs run in the repository root
    jobs = [(s, [sys.executable, str(Path(__file__).resolve()), *keep, "--seeds", "1", "--first-seed", str(s),
                 "--out", str(out.resolve())], str(out.resolve() / f"seed{s}.log")) for s in seeds]
    out.mkdir(parents=True, exist_ok=True)
    jobs_run = (runner.run_local(jobs, min(args.workers, len(jobs))) if args.ray is None
                else runner.run_ray(jobs, args.ray, args.workers or os.cpu_count() or 1))
    failed = []
    with runner.contextlib.closing(jobs_run) as results:
        for (s, _, log), rc in results:
            print(f"seed {s}: " + ("done" if rc == 0 else f"FAILED ({rc}): {runner.last_line(Path(log))}"), flush=True)
            failed += [] if rc == 0 else [s]
    return failed


def _list_of(kind):
    def parse(text):
        try:
            return [kind(x) for x in text.split(",") if x]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {text!r}") from None
    return parse


def main(argv: list[str] | None = None) -> int:
    """python experiments/baselines.py {compare,alpha,size,confusion} TASK [options]: the paper's comparisons."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] in (["-h"], ["--help"]):
        print(f"usage: baselines.py {{{','.join(COMMANDS)}}} TASK [options]  (each: baselines.py COMMAND --help)\n")
        print(__doc__)
        return 0
    if not argv or argv[0] not in COMMANDS:
        print(f"baselines.py: error: the first argument is one of {', '.join(COMMANDS)}, then the task", file=sys.stderr)
        return 2
    p = _Parser(prog=f"baselines.py {argv[0]}", description=main.__doc__)
    p.add_argument("task", help=f"{', '.join(sorted(TASKS))}, or FILE.py[:NAME] (your own Task)")
    p.add_argument("--seeds", type=_count("--seeds"), default=3, help="number of seeds (default 3)")
    p.add_argument("--first-seed", type=_count("--seed"), default=0, help="seeds are FIRST .. FIRST+N-1")
    p.add_argument("--every", type=_count("--every"), help="samples between testing-curve points "
                   "(default 10 PPO updates)")
    p.add_argument("--episodes", type=_count("--episodes"), default=20, help="starts per testing-curve point")
    p.add_argument("--out", type=Path, help=f"output folder (default runs/{argv[0]}-TASK)")
    if argv[0] == "compare":
        p.add_argument("--methods", type=_list_of(str), default=list(METHODS), help="comma-separated subset of "
                       + ",".join(METHODS))
    if argv[0] == "alpha":
        p.add_argument("--alphas", type=_list_of(float), default=[0, 1, 10, 30, 100])
    if argv[0] == "size":
        p.add_argument("--fractions", type=_list_of(float), default=[0.5, 1.0, 1.5])
    p.add_argument("--workers", type=_count("--workers"), help="seeds at once, each a job (default: one after "
                   "another in this process; with --ray, the number of CPUs)")
    p.add_argument("--ray", nargs="?", const="", metavar="ADDRESS", help="the seeds as Ray tasks (a local instance, "
                   "or the cluster at ADDRESS), as experiments/seeds.py --ray")
    args = p.parse_args(argv[1:])
    torch.set_num_threads(1)
    try:
        task = get_task(args.task)
    except RelayError as e:
        print(f"baselines.py: error: {e}", file=sys.stderr)
        return 2
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    every = args.every or 10 * task.ppo.n_envs * task.ppo.n_steps
    out = args.out or Path("runs") / f"{argv[0]}-{task.name}"
    compare_out = Path("runs") / f"compare-{task.name}" if argv[0] != "compare" else out
    try:
        if ((args.workers or 1) > 1 or args.ray is not None) and len(seeds) > 1:
            failed = run_seed_jobs(argv, args, seeds, out)
            if failed:
                print(f"baselines.py: seed(s) {failed} failed (logs in {out}); run the same command to retry them",
                      file=sys.stderr)
                return 1
        if argv[0] == "compare":
            bad = [m for m in args.methods if m.upper() not in METHODS]
            if bad:
                raise RelayError(f"unknown method(s) {bad}; choose from {','.join(METHODS)}")
            methods = tuple(m.upper() for m in args.methods)
            if "MANUAL" in methods and not task.subtasks:
                raise RelayError(f"task {task.name!r} lists no subtasks for MANUAL; drop it with --methods")
            compare(task, out, seeds, every, args.episodes, methods=methods)
        elif argv[0] == "alpha":
            alpha_sweep(task, out, seeds, args.alphas, every, args.episodes, compare_out=compare_out)
        elif argv[0] == "size":
            size_sweep(task, out, seeds, args.fractions, every, args.episodes, compare_out)
        else:
            confusion_report(task, compare_out, seeds, every, args.episodes, out)
        return 0
    except RelayError as e:
        print(f"baselines.py: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\nbaselines.py: interrupted; finished runs are saved under {out}; run the same command to continue",
              file=sys.stderr)
        return 130


COMMANDS = ("compare", "alpha", "size", "confusion")

if __name__ == "__main__":
    sys.exit(main())
