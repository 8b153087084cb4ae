"""Relay networks: Kumar, Ha, Liu, "Expanding Motor Skills using Relay Networks", CoRL 2018.

A hard motor skill is learned as a graph of small PPO policies: the root solves an easy version that
starts near the goal; each next policy starts further away (Eq. 3 over its parent's value function)
and is rewarded for reaching states that value function calls good, where control is handed over
(Eq. 4). In the paper's order: Task, graph (Sec. 3), Alg. 1, MANUAL, Eq. 3, Eq. 4, PolicySearch (3.1),
Alg. 3 (3.2), execution (3.3), Alg. 2 (3.4); then checkpoints, the CLI, the tasks (Appendix B). V: return units.
"""
from __future__ import annotations

import os

for _blas in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_blas, "1")  # before numpy loads: SLSQP's Eq. 3 answer varies with BLAS threads

import argparse
import copy
import dataclasses
import functools
import importlib.util
import json
import math
import shlex
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import gymnasium as gym
import numpy as np
import scipy.optimize
import torch

import envs
from ppo import PPO, Agent, NonFiniteError, PPOConfig, fit_value

class RelayError(Exception):
    """A user-facing error: printed as one line, exit code 2."""

# ---- Task: the MDP {S, A, r, T, rho, P} and the user's choices (rho_0, alpha, budgets) ---
@dataclass
class Subtask:
    """A node given by the user (MANUAL mode): rho_k, its parent (None: a root), env options.
    mu None (ours): rho_k where the parent leaves its zone under these env options (`zone_exits`), sigma a floor."""
    mu: np.ndarray | None
    sigma: np.ndarray
    parent: int | None
    env_kwargs: dict = field(default_factory=dict)

@dataclass
class Schedule:
    """When PolicySearch and Alg. 1 stop, and how they check (the paper gives no numbers: ours)."""
    root_steps: int = 200_000  # PPO budget of the root
    node_steps: int = 300_000  # PPO budget of every later node
    node_success: float = 0.9  # a node is done when its chain succeeds this often from rho_k, twice in a row
    node_eval_every: int = 5  # PPO updates between those checks
    node_eval_episodes: int = 32
    success_target: float = 0.95  # Alg. 1 line 10: "the graph succeeds from rho"
    max_nodes: int = 6
    eval_episodes: int = 100  # rollouts from rho of Alg. 1's line-10 check and of the final evaluation
    threshold_samples: int = 100  # M of Alg. 3
    regression_episodes: int = 64  # rollouts for the additional value regression

@dataclass
class Alg2:
    """Multiple chains (Alg. 2, Appendix A)."""
    roots: list = field(default_factory=list)  # (mu, sigma) of each chain's rho_0, in order
    merge_epsilon: float = 0.5  # line 16: merge when D_KL(rho_N~ || rho_{k+1}) < epsilon (`kl_gaussians`)
    edge_choice: str = "value"  # a merged node picks an edge by "value" (highest V) or at "random"

@dataclass
class Task:
    """A problem, as data. States s are the env's physical state (what `reset_to` installs), observations
    what the policies see; the Gaussians are diagonal (a std per state entry)."""
    name: str
    make_env: Callable[..., gym.Env]  # make_env(**env_kwargs): the task's env (no kwargs: the original task)
    obs_of_state: Callable  # (states (..., d), xp) -> observations (..., obs_dim)
    mu_rho: np.ndarray  # original start distribution rho = N(mu_rho, diag(sigma_rho^2))
    sigma_rho: np.ndarray
    mu_rho0: np.ndarray  # the root's simpler start distribution rho_0 (Alg. 1 line 3)
    sigma_rho0: np.ndarray
    sigma_node: np.ndarray  # std of rho_k for k >= 1 (Eq. 3 gives only the mean)
    state_low: np.ndarray  # box bounds on states for Eq. 3 and for sampled starts
    state_high: np.ndarray
    success: Callable[[np.ndarray, bool], bool]  # (observations (T+1, obs_dim), failed) -> success
    constraint: Callable | None = None  # C(s) >= 0 of Eq. 3: (states (..., d), xp) -> (..., m)
    valid_state: Callable[[np.ndarray], np.ndarray] | None = None  # projects sampled starts onto C(s) >= 0
    root_termination: Callable[[np.ndarray], np.ndarray] | None = None  # a root's T_0 failure, on obs (B, obs_dim)
    reset_to: Callable = lambda env, s, seed=None: env.reset(seed=seed, options={"state": s})[0]  # -> obs
    angles: tuple = ()  # state entries that are angles: differences wrapped to [-pi, pi)
    alpha: float = 30.0  # Eq. 4 relay bonus weight (paper: 30 in every experiment)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    schedule: Schedule = field(default_factory=Schedule)
    subtasks: list[Subtask] | None = None  # MANUAL mode: the nodes, in training order
    mode: str = "auto"  # "auto": Alg. 1 with Eq. 3; "manual": train `subtasks`
    switching: str = "parent"  # execution: "parent" (to the parent only), "any" (also non-parent), "max" (NR's)
    alg2: Alg2 = field(default_factory=Alg2)
    measures: dict = field(default_factory=dict)  # name -> fn(episode observations (T+1, obs_dim)) -> float

    def sample_states(self, mu, sigma, n: int, rng: np.random.Generator) -> np.ndarray:
        """n states from N(mu, diag(sigma^2)), (n, d), clipped to the box and made valid if the task says how."""
        s = np.clip(mu + sigma * rng.standard_normal((n, len(mu))), self.state_low, self.state_high)
        return s if self.valid_state is None else self.valid_state(s)

    def difference(self, a, b, xp=np):
        """a - b with the angle entries wrapped to [-pi, pi) (numpy, or differentiable torch)."""
        d, mask = a - b, np.isin(np.arange(len(self.mu_rho)), self.angles)
        if xp is np:
            return np.where(mask, np.arctan2(np.sin(d), np.cos(d)), d)
        return torch.where(torch.as_tensor(mask), torch.atan2(torch.sin(d), torch.cos(d)), d)

def configured(task: Task, **changes) -> Task:
    """A copy of `task` with fields of Task, Task.schedule or Task.alg2 changed by name (TypeError if none has it)."""
    groups = {"schedule": task.schedule, "alg2": task.alg2}
    inner = {g: {k: changes.pop(k) for k in list(changes) if k in o.__dataclass_fields__} for g, o in groups.items()}
    return dataclasses.replace(task, **changes,
                               **{g: dataclasses.replace(groups[g], **c) for g, c in inner.items() if c})

# ---- The graph Gamma: nodes N_k = {rho_k} and their edges {pi_k, V_k, V-bar_k} to the parent ---
@dataclass
class Node:
    mu: np.ndarray  # mean of rho_k
    sigma: np.ndarray  # std of rho_k
    parent: int | None  # index of the parent node; None: the dummy root N-bar
    agent: Agent  # pi_k and V_k
    v_bar: float = math.inf  # threshold of V_k (Alg. 3); inf until computed
    w: float | None = None  # Eq. 3 weight chosen from this node's V (Appendix D)
    samples: int = 0  # PPO training samples
    seconds: float = 0.0  # wall time to train this node, threshold included
    zone: np.ndarray | None = None  # Alg. 3's sampled starts with V_k > V-bar_k: Eq. 3's search starts
    env_kwargs: dict = field(default_factory=dict)  # env options pi_k trained under (MANUAL subtasks)
    chain: int = 0  # Alg. 2: the chain i this node (or edge) was trained in
    edge_of: int | None = None  # Alg. 2 merge: this entry is a second edge of node edge_of (starts from its rho)
    check: float | None = None  # Alg. 1 line 10: success from rho of the graph (chain) ending at this node
    done: bool | None = None  # its checks from rho_k reached the bar twice in a row
    alg3: dict | None = None  # Alg. 3's labelled starts {"starts", "start_obs", "good", "R_bar"}

def value(node: Node, obs: np.ndarray) -> np.ndarray:
    """V_k of raw observations (B, obs_dim) -> (B,)."""
    with torch.no_grad():
        return node.agent.value(obs).numpy().astype(np.float64)

TRUST_Z = 4.0  # ours: zones and Eq. 3 hold only states within this many std of the node's data (`in_zone`)
def in_zone(task: Task, node: Node, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The good zone {V_k(s) > V-bar_k} (B,) bool, and V_k (B,). V_k is known only where pi_k has been, so
    outside are (ours) states that end a root's T_0 and (the trust region) any obs entry > TRUST_Z std out."""
    v = value(node, obs)
    zone = (v > node.v_bar) & (np.abs(obs_z(node, obs)).max(-1) <= TRUST_Z)
    if node.parent is None and task.root_termination is not None:
        zone &= ~np.asarray(task.root_termination(obs), bool)
    return zone, v

def obs_z(node: Node, obs, xp=np):
    """Observations in std of what node k trained on (its observation normaliser); numpy or torch."""
    rms = node.agent.obs_rms
    mean, var = (rms.mean.numpy(), rms.var.numpy()) if xp is np else (rms.mean, rms.var)
    return (obs - mean) / xp.sqrt(var + 1e-8)

# ---- Sec. 3.1, Alg. 1 LearnRelayNetworks; MANUAL mode (Sec. 4.2) -------------------------
class Training:
    """The graph Gamma so far, its run folder, seed, log and watcher (curve.watch(graph, samples): on_update)."""

    def __init__(self, task: Task, out: Path, seed: int, log, mode: str, curve, merge: bool | None, graph: list):
        self.task, self.out, self.seed, self.log, self.mode, self.curve, self.merge, self.graph = \
            task, out, seed, log, mode, curve, merge, graph

    def watch(self):
        return None if self.curve is None else self.curve.watch(self.graph, sum(n.samples for n in self.graph))

    def finished(self, chain: int | None = None) -> int:
        """Checkpoint the graph; with `chain`, the node just trained (Alg. 1 lines 7-8, 16-17: add node, edge)."""
        if chain is not None:
            self.graph[-1].chain = chain
        save_graph(self.task, self.graph, self.out, self.seed, mode=self.mode, merge=self.merge)
        return len(self.graph) - 1

    def check(self, chain: list[int], name: str) -> float:
        """Alg. 1 line 10: the success rate of the graph (the chain's entries) from the original rho."""
        ev = evaluate(self.task, self.graph, self.seed + 100_000 + chain[-1], among=chain)
        self.graph[chain[-1]].check = float(ev.success.mean())
        self.finished()
        self.log(f"{name} of {len(chain)} node(s): success from rho {100 * ev.success.mean():.0f}% (mean return "
                 f"{ev.returns.mean():.1f})")
        return self.graph[chain[-1]].check

    def next_rho(self, k: int) -> np.ndarray:
        """Alg. 1 line 12 (Alg. 2 line 14): mu of rho_{k+1} from Eq. 3, over node k's V."""
        node, task = self.graph[k], self.task
        mu, info = solve_eq3(task, node)
        self.log(f"Eq. 3 (w = {node.w:.3g}): mu_rho_{len(self.graph)} = {np.round(mu, 3).tolist()}  V_{k} = "
                 f"{info['v']:.1f} (V-bar {node.v_bar:.1f}), SLSQP from {info['starts']} starts: {info['message']}"
                 + f" (re-solved inside the trust region, {TRUST_Z:g} std)" * info["trust_resolved"])
        return mu

def learn_relay_networks(task: Task, out: Path, seed: int = 0, resume: bool = False, max_nodes: int | None = None,
                         log=print, mode: str | None = None, curve=None, chains: int | None = None,
                         merge: bool = True) -> list[Node]:
    """Alg. 1 (mode "auto"), MANUAL, or with `chains` Alg. 2 (merge=False: Gamma'), checkpointing every finished
    node in `out` (and resuming from there). `max_nodes`: per chain."""
    mode = mode or task.mode
    if mode not in ("auto", "manual"):
        raise RelayError(f"mode must be 'auto' or 'manual', got {mode!r}")
    if mode == "manual" and not task.subtasks:
        raise RelayError(f"task {task.name!r} lists no subtasks, so it has no MANUAL mode")
    if chains is not None and mode == "manual":
        raise RelayError("--chains is Alg. 2 over Eq. 3's chains; MANUAL mode lists its own subtasks")
    if chains is not None and chains > len(task.alg2.roots):
        raise RelayError(f"--chains {chains}: task {task.name!r} has {len(task.alg2.roots)} chain root(s) (Alg2.roots)")
    src = out / "trained" if (out / "trained" / "graph.json").exists() else out  # `hand_out`'s: every trained node
    graph = load_graph(task, src, seed, mode=mode) if resume and (src / "graph.json").exists() else []
    if graph and chains is not None and json.loads((out / "graph.json").read_text()).get("merge", True) != merge:
        raise RelayError(f"{out} was trained {'without' if merge else 'with'} merging; resume it the same way")
    if resume:
        log(f"resuming from {len(graph)} finished node(s) in {out}")
    run = Training(task, out, seed, log, mode, curve, merge if chains is not None else None, graph)
    threads, _ = torch.get_num_threads(), torch.set_num_threads(1)  # small policies: as fast as 2 (benchmark/)
    try:
        if mode == "manual":
            return learn_manual(run, min(max_nodes or len(task.subtasks), len(task.subtasks)))
        if chains is not None:
            return learn_multi_relay_networks(run, chains, max_nodes or task.schedule.max_nodes)
        return alg1(run, max_nodes or task.schedule.max_nodes)
    finally:
        torch.set_num_threads(threads)  # the caller's setting back

def alg1(run: Training, max_nodes: int) -> list[Node]:
    """Alg. 1 LearnRelayNetworks, from the nodes `run` already has (resume); `hand_out` picks what it returns."""
    task, graph, log = run.task, run.graph, run.log
    if not graph:  # lines 2-8: PolicySearch from rho_0 under T_0, ComputeThreshold, add N_0 and its edge
        shutil.rmtree(run.out / "best", ignore_errors=True)  # not an earlier run's
        train_node(task, graph, task.mu_rho0, task.sigma_rho0, None, node_seed(run.seed, 0), log, on_update=run.watch())
        run.finished(0)
    while True:  # line 10
        k, rate = len(graph) - 1, run.check(list(range(len(graph))), "graph")
        if not (run.out / "best" / "graph.json").exists() or rate > load_graph(task, run.out / "best")[-1].check:
            save_graph(task, graph, run.out / "best", run.seed)  # as checked: node k + 1 will refit V_k (refit_parent)
        if rate >= task.schedule.success_target or k + 1 >= max_nodes:
            return hand_out(run)  # "while pi_k does not succeed from rho"
        mu = run.next_rho(k)  # line 12: rho_{k+1} = N(Eq. 3's answer, sigma_node^2)
        # lines 11, 13-17: T_{k+1}, PolicySearch on Eq. 4, ComputeThreshold, add N_{k+1} and its edge to N_k
        train_node(task, graph, mu, task.sigma_node, k, node_seed(run.seed, len(graph)), log, on_update=run.watch())
        run.finished(0)

def hand_out(run: Training) -> list[Node]:
    """Ours: the graph of Alg. 1's best line-10 check as it was then, if later nodes lowered it (all in out/trained)."""
    best, trained = load_graph(run.task, run.out / "best"), run.out / "trained"
    shutil.rmtree(trained, ignore_errors=True)
    if best[-1].check > run.graph[-1].check:
        run.log(f"handing out the graph of the best check: {len(best)} of {len(run.graph)} nodes (all in {trained})")
        save_graph(run.task, run.graph, trained, run.seed)  # first: a resume goes on from every trained node
        n, run.graph[:] = len(run.graph), best
        run.finished()
        for k in range(len(best), n):
            (run.out / f"node_{k}.pt").unlink(missing_ok=True)
    return run.graph

def learn_manual(run: Training, max_nodes: int) -> list[Node]:
    """MANUAL (paper, Sec. 4.2): Alg. 1's loop with node k's rho_k, parent and env from subtasks[k]."""
    task, graph = run.task, run.graph
    while not graph or not (run.check(list(range(len(graph))), "graph") >= task.schedule.success_target  # line 10
                            or len(graph) >= max_nodes):
        k, st, seed = len(graph), task.subtasks[len(graph)], node_seed(run.seed, len(graph))
        mu, sigma = (st.mu, st.sigma) if st.mu is not None else zone_exits(task, graph, st, seed, run.log)
        run.log(f"MANUAL subtask {k}: mu_rho_{k} = {np.round(mu, 3).tolist()}, parent {st.parent}, env {st.env_kwargs}")
        train_node(task, graph, mu, sigma, st.parent, seed, run.log, env_kwargs=st.env_kwargs, on_update=run.watch())
        run.finished(0)
    return graph

def zone_exits(task: Task, graph: list[Node], st: Subtask, seed: int, log=print) -> tuple[np.ndarray, np.ndarray]:
    """Ours, for mu None: N(mean, max(std, st.sigma)^2) of the first states outside the parent's zone in 2M rollouts
    of it alone from rho under st's env options (the humanoid's node 1 corrects where node 0 deviates, Sec. 4.1)."""
    if st.parent is None:
        raise RelayError("a MANUAL subtask without mu needs a parent: its rho is where the parent leaves its zone")
    p, n = graph[st.parent], 2 * task.schedule.threshold_samples
    starts = task.sample_states(task.mu_rho, task.sigma_rho, n, np.random.default_rng(seed))
    ro = execute(task, [dataclasses.replace(p, parent=None)], starts, seed, 0, st.env_kwargs, states=True)
    exits = [s[1 + np.argmax(~z)] for o, s in zip(ro.obs, ro.states) if not (z := in_zone(task, p, o[1:])[0]).all()]
    if not exits or exits[0] is None:
        raise RelayError(f"node {st.parent} never left its zone from rho" if not exits else
                         "a MANUAL subtask without mu needs the env's physical state: env.unwrapped.state")
    log(f"MANUAL subtask {len(graph)}: rho from node {st.parent}'s first zone exits in {len(exits)} of {n} rollouts")
    exits, lo, hi = np.array(exits, float), task.state_low, task.state_high
    return np.clip(exits.mean(0), lo, hi), np.where(lo == hi, 0.0, np.maximum(exits.std(0), st.sigma))  # x fixed

# ---- Eq. 3: mu_rho_k = argmin_s V_{k-1}(s) + w ||s - mu_rho||^2  s.t. V_{k-1}(s) >= V-bar, C(s) >= 0 ---
def appendix_d_w(v_good: np.ndarray, mu_k: np.ndarray, mu_rho: np.ndarray, difference=np.subtract) -> float:
    """Appendix D's w, ours: mean |V_k| of Alg. 3's good starts / ||mu_k - mu_rho||^2 (Eq. 3's terms start equal)."""
    return float(np.mean(np.abs(v_good))) / max(float(np.sum(difference(mu_k, mu_rho) ** 2)), 1e-8)

def with_grad(fn: Callable[[torch.Tensor], torch.Tensor]) -> Callable:
    """x -> (fn(x), its gradient or Jacobian) by autograd, for SLSQP."""
    def f(x):
        s = torch.tensor(x, dtype=torch.float64, requires_grad=True)
        y = fn(s)
        # a Jacobian's rows in one batched backward pass (the same numbers as row by row)
        (g,) = (torch.autograd.grad(y, s) if y.ndim == 0 else torch.autograd.grad(
            y, s, grad_outputs=torch.eye(len(y), dtype=y.dtype), is_grads_batched=True))
        return (float(y.detach()) if y.ndim == 0 else y.detach().numpy()), g.numpy()
    return f

def next_mu_rho(V: Callable[[torch.Tensor], torch.Tensor], v_bar: float, x0: np.ndarray, mu_rho: np.ndarray,
                w: float, constraint: Callable | None = None, bounds=None,
                difference: Callable | None = None) -> tuple[np.ndarray, dict]:
    """Eq. 3 by SLSQP, local, so from each start x0 (n, d), keeping the least violating answer of lowest objective
    (scaled by 1 / (|V-bar| + 1)). V: (d,) -> scalar tensor; constraint: (d,) -> (m,), >= 0 valid."""
    scale, mu_t = abs(v_bar) + 1.0, torch.as_tensor(mu_rho, dtype=torch.float64)
    difference = difference or (lambda a, b, xp: a - b)
    objective = with_grad(lambda s: (V(s) + w * (difference(s, mu_t, torch) ** 2).sum()) / scale)
    fns = [with_grad(lambda s: (V(s) - v_bar) / scale)]  # V_{k-1}(s) >= V-bar_{k-1}
    fns += [] if constraint is None else [with_grad(lambda s: constraint(s, torch))]  # C(s) >= 0
    cons = [{"type": "ineq", "fun": lambda x, c=c: c(x)[0], "jac": lambda x, c=c: c(x)[1]} for c in fns]
    violation = lambda x: max(0.0, max(-float(np.min(c["fun"](x))) for c in cons) - 1e-6)  # noqa: E731 (0: feasible)
    best = None
    for start in np.atleast_2d(np.asarray(x0, float)):
        res = scipy.optimize.minimize(objective, start, jac=True, method="SLSQP", constraints=cons,
                                      bounds=bounds, options={"maxiter": 500, "ftol": 1e-6})
        key = (violation(res.x), float(objective(res.x)[0]))
        if best is None or key < best[0]:
            best = (key, res, start)
    (viol, obj), res, start = best
    return res.x, {"success": bool(res.success) and viol == 0.0, "message": str(res.message), "nit": int(res.nit),
                   "starts": len(np.atleast_2d(x0)), "v": float(V(torch.as_tensor(res.x)).detach()),
                   "objective_start": float(objective(start)[0] * scale), "objective_end": obj * scale}

def value_of_state(task: Task, node: Node) -> Callable[[torch.Tensor], torch.Tensor]:
    """V_k as a differentiable function of the state, through task.obs_of_state."""
    return lambda s: node.agent.value(task.obs_of_state(s, torch).float()[None])[0].double()

def trust_constraint(task: Task, node: Node) -> Callable:
    """`in_zone`'s trust test as C(s) >= 0: TRUST_Z -/+ z(s) >= 0 for each observation entry."""
    def constraint(s, xp=torch):
        z = obs_z(node, task.obs_of_state(s, xp), xp)
        return torch.cat([TRUST_Z - z, TRUST_Z + z])
    return constraint

def solve_eq3(task: Task, node: Node) -> tuple[np.ndarray, dict]:
    """Alg. 1 line 12: Eq. 3 from mu_k and the 7 zone states nearest mu_rho, under C(s) and the box; an
    answer outside `in_zone`'s trust region is solved again inside it (T_0 is not imposed)."""
    zone = node.zone if node.zone is not None and len(node.zone) else np.zeros((0, len(node.mu)))
    starts = np.vstack([node.mu[None], zone[np.argsort(np.sum(task.difference(zone, task.mu_rho) ** 2, axis=1))[:7]]])
    solve = functools.partial(next_mu_rho, value_of_state(task, node), node.v_bar, starts,
                              task.mu_rho, node.w, bounds=list(zip(task.state_low, task.state_high)),
                              difference=task.difference)
    mu, info = solve(constraint=task.constraint)
    trust = trust_constraint(task, node)
    resolve = float(trust(torch.as_tensor(mu)).min()) < 0.0
    if resolve:
        parts = [c for c in (task.constraint, trust) if c is not None]
        mu, info = solve(constraint=lambda s, xp=torch: torch.cat([c(s, xp) for c in parts]))
    return mu, {**info, "trust_resolved": resolve}

# ---- Eq. 4: relay objective. T_{k+1} = T + (V_k(s) > V-bar_k); bonus alpha * V_k(s_tf) on hand-over ---
def relay_hook(task: Task, graph: list[Node], k: int):
    """Node k's PPO step hook: next observations (B, obs_dim) -> (terminate, bonus). The root: T_0's
    end, no bonus. A child: hand over in the parent's zone (Alg. 1 line 11), pay alpha * V_parent (Eq. 4)."""
    node = graph[k]
    if node.parent is None:
        end = task.root_termination or (lambda obs: np.zeros(len(obs), bool))
        return lambda obs: (np.asarray(end(obs), bool), np.zeros(len(obs)))
    def hook(obs):
        handed, v = in_zone(task, graph[node.parent], obs)
        return handed, np.where(handed, task.alpha * v, 0.0)
    return hook

def require_positive_bonus(parent: Node) -> None:
    """Ours: Eq. 4's bonus alpha * V_parent must be a reward; a parent of mean return R-bar <= 0 (Alg. 3) is refused."""
    if parent.alg3 is None:
        raise RelayError("a node saved without Alg. 3's labelled starts cannot be a parent here; train it again")
    if not (R_bar := parent.alg3["R_bar"]) > 0:
        raise RelayError(f"Eq. 4's relay bonus alpha * V needs returns above 0, but the parent's R-bar is {R_bar:.3g}: "
                         "shift the task's rewards up so that each step's is >= 0 (gymnasium.wrappers.TransformReward)")

# ---- PolicySearch (Alg. 1 lines 5, 14), the additional value regression, ComputeThreshold (6, 15) ---
class StartFrom(gym.Wrapper):
    """Starts every episode from a state drawn from N(mu, diag(sigma^2)) (a node's rho_k)."""

    def __init__(self, env: gym.Env, task: Task, mu: np.ndarray, sigma: np.ndarray):
        super().__init__(env)
        self.task, self.mu, self.sigma, self.rng = task, mu, sigma, np.random.default_rng()

    def reset(self, *, seed=None, options=None):
        self.rng = self.rng if seed is None else np.random.default_rng(seed)
        return self.task.reset_to(self.env, self.task.sample_states(self.mu, self.sigma, 1, self.rng)[0], seed), {}

def node_seed(seed: int, k: int) -> int:
    """Every node has its own seed, so a resumed run trains exactly what it would have."""
    return seed * 1000 + 17 * k + 1

def train_node(task: Task, graph: list[Node], mu: np.ndarray, sigma: np.ndarray, parent: int | None, seed: int,
               log=print, budget: int | None = None, label: str | None = None, env_kwargs: dict | None = None,
               agent: Agent | None = None, on_update: Callable[[int], None] | None = None) -> Node:
    """PolicySearch (Alg. 1 lines 5/14), the extra value regression, ComputeThreshold (6/15): a new node
    from N(mu, sigma^2) in task.make_env(**env_kwargs), appended to `graph`. `agent`: go on with it (CL)."""
    t0, k, env_kwargs, label = time.perf_counter(), len(graph), dict(env_kwargs or {}), label or f"node {len(graph)}"
    if parent is not None:
        require_positive_bonus(graph[parent])
    torch.manual_seed(seed)
    env = task.make_env(**env_kwargs)
    agent = agent or Agent(env.observation_space.shape[0], env.action_space.shape[0], task.ppo.hidden,
                           task.ppo.init_log_std, task.ppo.obs_clip)
    env.close()
    graph.append(node := Node(np.asarray(mu, float), np.asarray(sigma, float), parent, agent, env_kwargs=env_kwargs))
    train_policy(task, graph, seed, budget or (task.schedule.node_steps if parent is not None else
                                               task.schedule.root_steps), label, log, on_update)
    before, after = fit_value(agent, *regression_data(task, graph, k, seed + 3), seed=seed)  # the extra regression
    set_threshold(task, node, th := compute_threshold(task, graph, k, seed + 4))
    node.seconds = time.perf_counter() - t0
    log(f"[{label}] done: {node.samples:,d} samples, {node.seconds:.0f} s; value regression mse {before:.3g} -> "
        f"{after:.3g}; Alg. 3: R-bar {th['R_bar']:.1f}, {th['good'].mean() * 100:.0f}% good, V-bar {node.v_bar:.1f}")
    return node

def regression_data(task: Task, graph: list[Node], k: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The paper's "additional regression on the value function": `regression_targets` of node k's final
    deterministic policy under T_k (what execution runs) from 1.5 Sigma_k."""
    starts = task.sample_states(graph[k].mu, math.sqrt(1.5) * graph[k].sigma, task.schedule.regression_episodes,
                                np.random.default_rng(seed))
    return regression_targets(task, graph[k], rollout_node(task, graph, k, starts, seed))

def regression_targets(task: Task, node: Node, ro: Rollouts) -> tuple[np.ndarray, np.ndarray]:
    """(obs, return-to-go) of node k's rollouts `ro`; a time-limit cut bootstraps with V, as in training."""
    gamma = task.ppo.gamma
    tails = [0.0 if f or h else gamma * float(value(node, o[-1:])[0]) for o, f, h in zip(ro.obs, ro.failed, ro.handed)]
    return (np.concatenate([o[:-1] for o in ro.obs]),
            np.concatenate([returns_to_go(r, g, gamma) for r, g in zip(ro.rewards, tails)]))

def returns_to_go(rew: np.ndarray, tail: float, gamma: float) -> np.ndarray:
    """y_t = r_t + gamma y_{t+1}; the last y = r_T + tail (what follows, discounted already)."""
    y, g = np.zeros(len(rew)), None
    for t in reversed(range(len(rew))):
        g = y[t] = rew[t] + (tail if g is None else gamma * g)
    return y

def train_policy(task: Task, graph: list[Node], seed: int, budget: int, label: str, log=print,
                 on_update: Callable[[int], None] | None = None) -> None:
    """PPO on the last node under T_k and Eq. 4. Ours: its chain is checked from rho_k every node_eval_every updates
    in node k's physics (a MANUAL subtask's env options; done: two checks >= node_success), each
    check refits V_parent (`refit_parent`), and a child keeps the policy of its last check if done, else of its best
    (children peak, then exploit V_parent), its parent as then; a root keeps PPO's last update, as PolicySearch."""
    k, node, sch = len(graph) - 1, graph[-1], task.schedule
    p = None if node.parent is None else graph[node.parent]
    # the parent's own regression data, so that fitting it to hand-over states keeps its own rho
    parent_data = None if p is None else [regression_data(task, graph, node.parent, seed + 6)]
    fns = [lambda: StartFrom(task.make_env(**node.env_kwargs), task, node.mu, node.sigma)] * task.ppo.n_envs
    ppo = PPO(fns, task.ppo, agent=node.agent, step_hook=relay_hook(task, graph, k), seed=seed)
    ended_by = (("hand-over", "hook_end_rate") if p is not None else ("T0/T-end", "end_rate")
                if task.root_termination is not None else None)  # what ends node k's episodes, its rate in info
    rho_name, eval_rng = f"rho_{k}" if ended_by else "rho", np.random.default_rng(seed + 1)
    best = {"rate": -1.0, "update": 0, "snap": None}  # the best-checked policy so far
    last = {"rate": -1.0, "update": -1, "snap": None, "streak": 0, "final": 0}  # the last check; the last update
    def callback(info):
        if on_update is not None:
            on_update(info["samples"])
        last["final"] = info["update"]
        line = (f"[{label}] update {info['update']:3d}/{info['n_updates']}  samples {info['samples']:8,d}  return "
                f"{info['mean_return']:10.1f}  " + (f"{ended_by[0]:>9} {100 * info[ended_by[1]]:5.1f}%  " if ended_by
                                                    else "") + f"{info['steps_per_s']:6.0f} steps/s")
        if info["update"] % sch.node_eval_every:
            if info["update"] % 5 == 0:
                log(line)
            return False
        starts = task.sample_states(node.mu, node.sigma, sch.node_eval_episodes, eval_rng)
        ro = execute(task, graph, starts, seed + 2, start_node=k, env_kwargs=node.env_kwargs)  # in node k's physics
        rate = float(ro.success.mean())
        last.update(rate=rate, update=info["update"], snap=(snapshot(node), snapshot(p)) if p else None,
                    streak=last["streak"] + 1 if rate >= sch.node_success else 0)
        log(f"{line}  chain success from {rho_name} {100 * rate:5.1f}%")
        if rate > best["rate"]:
            best.update(rate=rate, update=info["update"], snap=last["snap"])
        if p is not None:
            refit_parent(task, graph, k, ro, parent_data, seed + info["update"])
        return last["streak"] >= 2
    try:
        ppo.learn(budget, callback)
    finally:
        ppo.close()
    node.samples, node.done = ppo.samples, last["streak"] >= 2
    kept = last if node.done else best
    if kept["snap"] is not None:  # keep-best, children only: the policy of check `kept`, and its parent as then
        restore(node, kept["snap"][0])
        restore(p, kept["snap"][1])
        if kept is best and best["update"] != last["final"]:
            log(f"[{label}] not done; keeping the policy of update {best['update']} (chain success "
                f"{100 * best['rate']:.1f}%; {100 * last['rate']:.1f}% at the last check)")

def snapshot(node: Node) -> tuple:
    """pi_k, V_k (with their normalisers) and the threshold, zone and w of V_k: a node as it is now."""
    return copy.deepcopy(node.agent.state_dict()), node.v_bar, node.zone, node.w

def restore(node: Node, snap: tuple) -> None:
    node.agent.load_state_dict(snap[0])
    node.v_bar, node.zone, node.w = snap[1:]

def refit_parent(task: Task, graph: list[Node], k: int, ro: Rollouts, data: list, seed: int) -> None:
    """Ours (hand-over regression): V_parent fitted to the returns after the child's hand-overs, then V-bar."""
    p = graph[graph[k].parent]
    data.append(handover_targets(task, graph, k, ro))
    fit_value(p.agent, *(np.concatenate(z) for z in zip(*data)), seed=seed)
    set_threshold(task, p, p.alg3)

def handover_targets(task: Task, graph: list[Node], k: int, ro: Rollouts) -> tuple[np.ndarray, np.ndarray]:
    """(obs, Eq. 4 return-to-go) of the steps parent p was in control after node k handed over in `ro`: p's
    rewards, then alpha V of p's parent, gamma V_p where cut (time limit, non-parent switch), 0 at a failure."""
    p, gamma = graph[k].parent, task.ppo.gamma
    pp = graph[p].parent
    X, Y = [np.zeros((0, ro.obs[0].shape[1]), np.float32)], [np.zeros(0)]
    for obs, act, rew, failed in zip(ro.obs, ro.active, ro.rewards, ro.failed):
        t = int(np.argmax(act[:len(rew)] != k))  # the first step node k was not in control, if any
        if act[t] != p:
            continue
        out = np.flatnonzero(act[t:len(rew)] != p)
        end = t + int(out[0]) if len(out) else len(rew)
        handed_on = len(out) and pp is not None and act[end] == pp  # p handed over in turn: its Eq. 4 bonus
        tail = (task.alpha * float(value(graph[pp], obs[end:end + 1])[0]) if handed_on else 0.0 if failed and not
                len(out) else gamma * float(value(graph[p], obs[end:end + 1])[0]))  # else cut: bootstrap
        X.append(obs[t:end])
        Y.append(returns_to_go(rew[t:end], tail, gamma))
    return np.concatenate(X), np.concatenate(Y)

# ---- Sec. 3.2, Alg. 3 ComputeThreshold, with the classifier an exhaustive 1-D split (a decision stump) ---
def best_split(v: np.ndarray, good: np.ndarray) -> float:
    """V-bar of best accuracy of "V > V-bar" for `good`, over every split; ties to the highest (conservative)."""
    order = np.argsort(v, kind="stable")
    v, y = np.asarray(v, float)[order], np.asarray(good, bool)[order]
    M = len(v)
    # split j: samples [0, j) predicted bad, [j, M) predicted good
    correct = np.concatenate([[0], np.cumsum(~y)]) + y.sum() - np.concatenate([[0], np.cumsum(y)])  # (M + 1,)
    valid = np.r_[True, v[1:] > v[:-1], True]  # equal neighbours cannot be separated
    j = int(np.flatnonzero(valid & (correct == correct[valid].max()))[-1])
    return float(np.nextafter(v[0], -np.inf) if j == 0 else v[-1] if j == M else (v[j - 1] + v[j]) / 2)

def compute_threshold(task: Task, graph: list[Node], k: int, seed: int) -> dict:
    """Alg. 3 lines 3-13 for node k: M starts from 1.5 Sigma_k, rolled out (ours) under T_k, labelled by J_k."""
    node, rng = graph[k], np.random.default_rng(seed)
    starts = task.sample_states(node.mu, math.sqrt(1.5) * node.sigma, task.schedule.threshold_samples, rng)  # line 3
    ro = rollout_node(task, graph, k, starts, seed)  # line 4
    R = ro.discounted  # line 5: R_i = J(tau_i)
    R_bar = R[~ro.failed].mean() if not ro.failed.all() else R.mean()  # line 6 (all failed: the mean of all)
    return {"R_bar": float(R_bar), "good": R > R_bar, "starts": starts, "start_obs": ro.start_obs}  # lines 7-13

def set_threshold(task: Task, node: Node, th: dict) -> None:
    """Alg. 3 line 14 for V_k as it is now, on compute_threshold's labels `th`; also the zone and w."""
    v = value(node, th["start_obs"])
    node.v_bar = best_split(v, th["good"])
    node.zone = th["starts"][v > node.v_bar]
    node.w = appendix_d_w(v[th["good"]] if th["good"].any() else v, node.mu, task.mu_rho, task.difference)
    node.alg3 = th

# ---- Sec. 3.3, applying relay networks: batched rollouts, one env per episode, one torch call per node ---
@dataclass
class Rollouts:
    returns: np.ndarray  # (B,) undiscounted sum of env rewards
    discounted: np.ndarray  # (B,) J of the rollout: sum gamma^t r_t (+ alpha gamma^tf g, Eq. 4)
    failed: np.ndarray  # (B,) ended by a failure condition of T (or T_0 for the root)
    handed: np.ndarray  # (B,) ended by a hand-over to the parent (single-node rollouts)
    judge: Callable[[np.ndarray, bool], bool]  # task.success
    obs: list  # per episode (T+1, obs_dim) observations
    active: list  # per episode (T+1,) index of the node in control
    rewards: list  # per episode (T,) rewards, relay bonus included
    starts: np.ndarray  # (B, d) the start states
    states: list | None = None  # per episode (T+1, d) env.unwrapped.state if asked for (`execute(states=True)`)
    start_obs = property(lambda self: np.array([o[0] for o in self.obs]))  # (B, obs_dim)

    success = functools.cached_property(  # (B,) task.success of each episode, judged when first asked for
        lambda self: np.array([self.judge(o, bool(f)) for o, f in zip(self.obs, self.failed)], bool))

def _rollouts(task: Task, graph: list[Node], starts: np.ndarray, seed: int, env_kwargs: dict,
              first: Callable, rule: Callable, ends_fail: bool = False, states: bool = False) -> Rollouts:
    """Deterministic policies from `starts` (B, d), one env per episode in lockstep. `first(obs)`: the nodes
    in control (B,); after each step `rule(obs, active)`: (nodes next, episodes it ends, their bonus); an
    end by the rule is a failure if `ends_fail` (T_0), else a hand-over; `states`: keep env.unwrapped.state."""
    B, gamma, gen = len(starts), task.ppo.gamma, torch.Generator().manual_seed(seed)
    env_list = [task.make_env(**env_kwargs) for _ in range(B)]
    obs = np.stack([task.reset_to(e, s, seed + i) for i, (e, s) in enumerate(zip(env_list, starts))]).astype(np.float32)
    active, alive = first(obs), np.ones(B, bool)
    ret, disc, failed, handed, t = np.zeros(B), np.zeros(B), np.zeros(B, bool), np.zeros(B, bool), 0
    obs_hist, act_hist, rew_hist = [[o.copy()] for o in obs], [[a] for a in active], [[] for _ in range(B)]
    state_hist = [[getattr(e.unwrapped, "state", None) if states else None] for e in env_list]  # if the env has one
    while alive.any():
        stepped, env_end = alive.copy(), np.zeros(B, bool)
        actions = np.zeros((B, env_list[0].action_space.shape[0]), np.float32)
        for k in np.unique(active[stepped]):
            idx = np.flatnonzero(stepped & (active == k))
            actions[idx] = graph[k].agent.act(obs[idx], True, gen)
        for i in np.flatnonzero(stepped):
            a = np.clip(actions[i], env_list[i].action_space.low, env_list[i].action_space.high)
            obs[i], r, term, trunc, _ = env_list[i].step(a)
            ret[i], disc[i] = ret[i] + r, disc[i] + gamma ** t * r
            rew_hist[i].append(r)
            failed[i] |= term
            env_end[i] = term or trunc
        active, ended, bonus = rule(obs, active)
        ended &= stepped & ~failed  # a failure pays no relay bonus
        for i in np.flatnonzero(ended):
            disc[i] += gamma ** t * bonus[i]  # Eq. 4: alpha gamma^t V_parent(s_tf), t the step reaching s_tf
            rew_hist[i][-1] += bonus[i]
        failed, handed = failed | (ended & ends_fail), handed | (ended & (not ends_fail))  # T_0 ends: failures
        for i in np.flatnonzero(stepped):
            obs_hist[i].append(obs[i].copy())
            act_hist[i].append(active[i])
            state_hist[i].append(getattr(env_list[i].unwrapped, "state", None) if states else None)
        alive = stepped & ~(env_end | ended)
        t += 1
    for e in env_list:
        e.close()
    return Rollouts(ret, disc, failed, handed, task.success, [np.array(h) for h in obs_hist],
                    [np.array(a) for a in act_hist], [np.array(r) for r in rew_hist], np.asarray(starts),
                    [np.array(h) for h in state_hist])

def rollout_node(task: Task, graph: list[Node], k: int, starts: np.ndarray, seed: int) -> Rollouts:
    """Node k alone under its T_k (Alg. 1 line 11), as PPO trains it: a hand-over pays Eq. 4, T_0 fails."""
    hook, node = relay_hook(task, graph, k), graph[k]
    return _rollouts(task, graph, starts, seed, node.env_kwargs, lambda obs: np.full(len(obs), k),
                     lambda obs, active: (active, *hook(obs)), ends_fail=node.parent is None)

def execute(task: Task, graph: list[Node], starts: np.ndarray, seed: int, start_node: int | None = None,
            env_kwargs: dict | None = None, among: list[int] | None = None, states: bool = False) -> Rollouts:
    """Applying relay networks: from each start, at `start_node` or (the paper) the node of highest V(s),
    switching by `_switch` until T ends the episode. `among`: the entries it may use (an Alg. 2 chain's)."""
    if task.switching not in ("parent", "any", "max") or task.alg2.edge_choice not in ("value", "random"):
        raise RelayError(f"task.switching must be 'parent', 'any' or 'max' and task.alg2.edge_choice 'value' or "
                         f"'random', got {task.switching!r} and {task.alg2.edge_choice!r}")
    rng = np.random.default_rng(seed)  # Alg. 2's random edge choice
    allowed = np.ones(len(graph), bool) if among is None else np.isin(np.arange(len(graph)), list(among))
    ks = np.flatnonzero(allowed)
    def first(obs):  # start_node, or the node of highest V (a merged node then picks its edge)
        active = np.full(len(obs), start_node) if start_node is not None else _choose_edge(task, graph, ks[np.argmax(
            np.stack([value(graph[k], obs) for k in ks]), axis=0)], obs, np.ones(len(obs), bool), rng, allowed)
        return _switch(task, graph, active, obs, rng, allowed)
    return _rollouts(task, graph, starts, seed, env_kwargs or {}, first, lambda obs, active: (
        _switch(task, graph, active, obs, rng, allowed), np.zeros(len(obs), bool), np.zeros(len(obs))), states=states)

def evaluate(task: Task, graph: list[Node], seed: int, n: int | None = None, among: list[int] | None = None,
             start_node: int | None = None, states: bool = False):
    """The graph (or the chain `among`) from the ORIGINAL rho on `n` seeded starts (default eval_episodes)."""
    return execute(task, graph, task.sample_states(task.mu_rho, task.sigma_rho, n or task.schedule.eval_episodes,
                   np.random.default_rng(seed)), seed, start_node, among=among, states=states)

def _choose_edge(task: Task, graph: list[Node], active: np.ndarray, obs: np.ndarray, entered: np.ndarray,
                 rng: np.random.Generator, allowed: np.ndarray) -> np.ndarray:
    """Where control just `entered` (B,) a merged node j (Alg. 2): its `allowed` edge of highest V, or a random one."""
    active = active.copy()
    for j in sorted({n.edge_of for n in graph} - {None}):
        entries = [j] + [e for e, n in enumerate(graph) if n.edge_of == j]
        idx = np.flatnonzero(entered & np.isin(active, entries))
        entries = [e for e in entries if allowed[e]]
        if not len(idx) or not entries:
            continue
        if task.alg2.edge_choice == "value":
            active[idx] = np.asarray(entries)[np.argmax(np.stack([value(graph[e], obs[idx]) for e in entries]), 0)]
        else:
            active[idx] = rng.choice(entries, size=len(idx))
    return active

def _hand_over(task: Task, graph: list[Node], active: np.ndarray, obs: np.ndarray, rng: np.random.Generator,
               allowed: np.ndarray) -> np.ndarray:
    """Control to the parent while in the parent's zone (levels in one step); a merged parent picks an edge."""
    active = active.copy()
    for _ in range(len(graph)):
        parents = np.array([-1 if graph[k].parent is None else graph[k].parent for k in active])
        moved = np.zeros(len(active), bool)
        for p in np.unique(parents[parents >= 0]):
            idx = np.flatnonzero(parents == p)
            good = in_zone(task, graph[p], obs[idx])[0]
            active[idx[good]], moved[idx[good]] = p, True
        if not moved.any():
            break
        active = _choose_edge(task, graph, active, obs, moved, rng, allowed)
    return active

def _switch(task: Task, graph: list[Node], active: np.ndarray, obs: np.ndarray, rng: np.random.Generator,
            allowed: np.ndarray) -> np.ndarray:
    """task.switching: "parent": hand over while V_parent(s) > V-bar_parent; "any" (the paper's non-parent
    switching): also, where (ours) the state has left the active node's zone, to the allowed node of highest
    V(s), then to parents again; "max" (NR's execution): the allowed node of highest V(s), every step."""
    active = _hand_over(task, graph, active, obs, rng, allowed)
    if task.switching == "any" and len(graph) > 1:
        zone, v = (np.stack(z) for z in zip(*(in_zone(task, n, obs) for n in graph)))  # (K, B)
        left = ~zone[active, np.arange(len(obs))]
        active[left] = np.argmax(np.where(allowed[:, None], v[:, left], -np.inf), axis=0)
        active = _hand_over(task, graph, active, obs, rng, allowed)
    elif task.switching == "max":
        active = np.argmax(np.where(allowed[:, None], np.stack([value(n, obs) for n in graph]), -np.inf), axis=0)
    return active

# ---- Sec. 3.4, Alg. 2 LearnMultiRelayNetworks (Appendix A): chains, merged when D_KL < epsilon ---
def learn_multi_relay_networks(run: Training, chains: int, max_nodes: int) -> list[Node]:
    """Alg. 2: chain i grown by Alg. 1 from task.alg2.roots[i]; where Eq. 3 proposes a rho_{k+1} within
    D_KL < epsilon of a node N~ of an earlier chain (and run.merge), a policy from rho_N~ relaying to N_k
    is trained instead: a second edge of N~, which ends chain i."""
    task, graph, log, eps = run.task, run.graph, run.log, run.task.alg2.merge_epsilon
    for i, (mu0, sigma0) in enumerate(task.alg2.roots[:chains]):  # line 4
        chain = [j for j, n in enumerate(graph) if n.chain == i]
        if not chain:  # lines 5-10: the chain's root from its rho_0
            train_node(task, graph, mu0, sigma0, None, node_seed(run.seed, len(graph)), log,
                       label=f"chain {i} node {len(graph)}", on_update=run.watch())
            chain.append(run.finished(i))
        while graph[chain[-1]].edge_of is None:  # a merge ends the chain (line 20's break)
            k = chain[-1]
            if run.check(chain, f"chain {i}") >= task.schedule.success_target or len(chain) >= max_nodes:
                break  # line 12
            mu = run.next_rho(k)  # line 14
            near = nearest_node(task, graph, mu, task.sigma_node, i)  # line 16
            if near is not None:
                log(f"Alg. 2: nearest earlier-chain node {near[0]}, D_KL(rho_{near[0]} || rho_{len(graph)}) = "
                    f"{near[1]:.3f} (epsilon {eps:g}" + ("" if run.merge else ", merging off") + ")")
            j = near[0] if run.merge and near is not None and near[1] < eps else None
            # lines 17-20: from N~'s rho, relaying to N_k (a second edge of N~); else lines 13, 15, 22-25 as Alg. 1's
            train_node(task, graph, mu if j is None else graph[j].mu, task.sigma_node if j is None else graph[j].sigma,
                       k, node_seed(run.seed, len(graph)), log, on_update=run.watch(),
                       label=f"chain {i} node {len(graph)}" if j is None else f"chain {i} merge edge {j}->{k}")
            if j is not None:
                graph[-1].edge_of = j
                log(f"Alg. 2: chain {i} merged into node {j} (node {j} now hands over to {graph[j].parent} or {k})")
            chain.append(run.finished(i))
    return graph

def kl_gaussians(task: Task, mu0: np.ndarray, sigma0: np.ndarray, mu1: np.ndarray, sigma1: np.ndarray) -> float:
    """D_KL(N(mu0, diag sigma0^2) || N(mu1, diag sigma1^2)) = 1/2 sum_i [ (sigma0_i / sigma1_i)^2 + (mu0_i - mu1_i)^2
    / sigma1_i^2 - 1 - ln (sigma0_i / sigma1_i)^2 ], angles wrapped; epsilon 0.5: means < 1 std apart (equal sigmas)."""
    d = task.difference(np.asarray(mu0, float), np.asarray(mu1, float))
    s0, s1 = np.asarray(sigma0, float), np.asarray(sigma1, float)
    fixed = (s0 == 0) & (s1 == 0)  # no spread in either (the robots' x and y): left out, else 0/0
    if np.any((s0 == 0) != (s1 == 0)):
        return math.inf  # a point mass against a spread
    d, r = d[~fixed], (s0[~fixed] / s1[~fixed]) ** 2
    return 0.5 * float(np.sum(r + d ** 2 / s1[~fixed] ** 2 - 1.0 - np.log(r)))

def nearest_node(task: Task, graph: list[Node], mu: np.ndarray, sigma: np.ndarray, chain: int):
    """Alg. 2 line 16: (index, D_KL) of the earlier chains' node (the set D) nearest N(mu, sigma^2), or None."""
    nodes = [j for j, n in enumerate(graph) if n.chain < chain and n.edge_of is None]
    kl = [kl_gaussians(task, graph[j].mu, graph[j].sigma, mu, sigma) for j in nodes]
    return (nodes[int(np.argmin(kl))], float(min(kl))) if nodes else None

# ---- Checkpoints: graph.json (nodes, edges, thresholds) + node_k.pt (pi_k, V_k) --------
ARRAYS = {"mu": float, "sigma": float, "zone": float, "starts": float, "start_obs": np.float32, "good": bool}

def save_graph(task: Task, graph: list[Node], out: Path, seed: int, mode: str = "auto", merge: bool | None = None):
    """Every node's pi_k, V_k in node_k.pt, the rest in graph.json (each file replaced atomically)."""
    out.mkdir(parents=True, exist_ok=True)
    plain = lambda d: {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in d.items()}  # noqa: E731
    nodes = []
    for k, n in enumerate(graph):
        n.agent.save(out / f"node_{k}.pt.tmp")
        os.replace(out / f"node_{k}.pt.tmp", out / f"node_{k}.pt")  # a kill mid-write leaves the earlier file
        m = plain({f.name: getattr(n, f.name) for f in dataclasses.fields(Node) if f.name != "agent"})
        nodes.append({**m, "alg3": n.alg3 and plain(n.alg3), "file": f"node_{k}.pt"})
    meta = {"task": task.name, "seed": seed, "mode": mode, "state_dim": len(task.mu_rho), "nodes": nodes}
    write_atomic(out / "graph.json", json.dumps(meta if merge is None else {**meta, "merge": merge}, indent=1))

def write_atomic(path: Path, text: str) -> None:
    """Write through a temporary file and a rename: a kill mid-write leaves the previous file intact."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)

def load_graph(task: Task, out: Path, seed: int | None = None, mode: str | None = None) -> list[Node]:
    """Load a saved graph; RelayError (one line) on a missing, corrupt or mismatched one."""
    if not (path := Path(out) / "graph.json").exists():
        raise RelayError(f"no saved graph in {out} (graph.json missing)")
    try:
        nodes_meta = (meta := json.loads(path.read_text()))["nodes"]
    except (ValueError, KeyError, TypeError) as e:
        raise RelayError(f"{path}: corrupt graph file ({type(e).__name__})") from None
    if meta.get("task") != task.name:
        raise RelayError(f"{path} holds a graph for task {meta.get('task')!r}, not {task.name!r}")
    if seed is not None and meta.get("seed") != seed:
        raise RelayError(f"{path} was trained with --seed {meta.get('seed')}, not {seed}; resume with that seed")
    if mode is not None and meta.get("mode", "auto") != mode:
        raise RelayError(f"{path} holds a {meta.get('mode', 'auto')} graph, not {mode}; resume it in that mode")
    arrays = lambda d: {k: v if v is None or k not in ARRAYS else np.array(v, ARRAYS[k]) for k, v in d.items()}  # noqa
    graph, names = [], {f.name for f in dataclasses.fields(Node)} - {"agent", "alg3"}
    for m in nodes_meta:
        try:
            node = Node(**arrays({k: v for k, v in m.items() if k in names}), agent=None,
                        alg3=m.get("alg3") and arrays(m["alg3"]))
            node.zone = None if node.zone is None else node.zone.reshape(-1, len(node.mu))
            node.agent = Agent.load(Path(out) / m["file"])  # ValueError: not a readable agent checkpoint
        except (KeyError, TypeError, ValueError) as e:
            raise RelayError(f"{path}: corrupt node entry ({type(e).__name__}: {e})") from None
        graph.append(node)
    if graph and graph[0].agent.obs_dim != (obs_dim := task.make_env().observation_space.shape[0]):
        raise RelayError(f"{path}: the saved policies observe {graph[0].agent.obs_dim} numbers, task {task.name!r} "
                         f"gives {obs_dim}")
    return graph

# ---- CLI: python relay.py TASK [--out DIR] [--seed N] [--resume] [--evaluate DIR] ...-----------
def summary(task: Task, graph: list[Node], ev: Rollouts, seed: int, wall: float | None, out: Path) -> dict:
    """The CLI's result: the graph from rho, node 0 alone from the same starts; `wall`: None if not all trained;
    samples, seconds and Alg. 1's checks of every node trained (`hand_out`'s out/trained, else the graph's)."""
    trained = load_graph(task, out / "trained") if (out / "trained" / "graph.json").exists() else graph
    def result(ro):  # success, mean return and the task's per-episode measures (Task.measures)
        return {"success_rate": float(ro.success.mean()), "mean_return": float(ro.returns.mean()),
                **{f"mean_{k}": float(np.mean([fn(o) for o in ro.obs])) for k, fn in task.measures.items()}}
    return {"task": task.name, "seed": seed, "nodes": len(graph), "trained_nodes": len(trained), "samples":
            int(sum(n.samples for n in trained)), "checks": [n.check for n in trained], "wall_seconds": None if wall
            is None else round(wall, 1), "node_seconds": round(sum(n.seconds for n in trained), 1),
            "eval_episodes": len(ev.returns), **result(ev),
            "root_alone": result(execute(task, graph[:1], ev.starts, seed)) if len(graph) > 1 else None,
            "per_node": [{"node": k, "parent": n.parent, "mu_rho": np.round(n.mu, 4).tolist(), "v_bar": n.v_bar,
                          "samples": n.samples, "seconds": round(n.seconds, 1)} for k, n in enumerate(graph)]}

def print_summary(s: dict, log=print) -> None:
    measures = lambda d: "".join(f", mean {k[5:].replace('_', ' ')} {v:.2f}" for k, v in d.items()  # noqa: E731
                                 if k.startswith("mean_") and k != "mean_return" and v is not None)
    log(f"\n{'node':>4} {'parent':>6} {'mu_rho':<36} {'V-bar':>12} {'samples':>9} {'seconds':>8}")
    for n in s["per_node"]:
        log(f"{n['node']:>4} {str(n['parent']):>6} {'[' + ', '.join(f'{v:.2f}' for v in n['mu_rho']) + ']':<36} "
            f"{n['v_bar']:>12.1f} {n['samples']:>9,d} {n['seconds']:>8.1f}")
    wall, trained = s["wall_seconds"], s.get("trained_nodes", s["nodes"])
    log(f"task {s['task']}, seed {s['seed']}: {s['nodes']} node{'s' * (s['nodes'] != 1)}"
        + f" (of {trained} trained)" * (trained != s["nodes"]) + f", {s['samples']:,d} samples, "
        + (f"{wall:.0f} s; " if wall is not None else f"{s['node_seconds']:.0f} s of node training; ")
        + f"success from rho {100 * s['success_rate']:.0f}% over {s['eval_episodes']} fresh rollouts, mean return "
        f"{s['mean_return']:.1f}" + measures(s))
    if s["root_alone"]:
        log(f"node 0 alone from the same starts: success {100 * s['root_alone']['success_rate']:.0f}%, mean return "
            f"{s['root_alone']['mean_return']:.1f}" + measures(s["root_alone"]))

class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit code 2
        self.exit(2, f"{self.prog}: error: {message}\n")

def _count(name):
    def parse(text):
        v = int(text) if text.removeprefix("-").isdecimal() else None
        if v is None or v < 0 or (name != "--seed" and v == 0):
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}" if v is None else
                                             f"{name} must be {'>= 0' if name == '--seed' else '>= 1'}, got {v}")
        return v
    return parse

def parser() -> argparse.ArgumentParser:
    p = _Parser(prog="relay.py", description="Relay networks (Kumar, Ha, Liu, CoRL 2018): learn a graph of PPO "
                "policies that relay to each other, or evaluate a saved one; the paper's experiments: experiments/")
    p.add_argument("task", help=f"{', '.join(sorted(TASKS))}, or FILE.py[:NAME]: a Task of your own (default `task`)")
    p.add_argument("--out", type=Path, help="run folder (default runs/TASK)")
    p.add_argument("--seed", type=_count("--seed"), default=0, help="random seed (default 0)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run from its last finished node")
    p.add_argument("--evaluate", type=Path, metavar="DIR", help="re-evaluate the graph saved in DIR, no training")
    p.add_argument("--episodes", type=_count("--episodes"), help="rollouts from rho per check (default 100)")
    p.add_argument("--max-nodes", type=_count("--max-nodes"), help="stop Alg. 1 after this many nodes")
    p.add_argument("--mode", choices=["auto", "manual"], help="Alg. 1 with Eq. 3, or the task's subtasks (MANUAL)")
    p.add_argument("--chains", type=_count("--chains"), help="Alg. 2: this many chains from the task's chain roots")
    p.add_argument("--no-merge", action="store_true", help="with --chains: never merge (the paper's Gamma')")
    return p

def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = (p := parser()).parse_args(argv)
    if args.no_merge and args.chains is None:
        p.error("--no-merge needs --chains N")
    torch.set_num_threads(1)  # small networks: 1 thread is as fast as 2 (benchmark/ppo_vs_sb3.py)
    out = None
    try:
        task = get_task(args.task)
        task.schedule.eval_episodes = args.episodes or task.schedule.eval_episodes
        out = args.out or Path("runs") / (task.name + ("" if args.chains is None else f"-chains{args.chains}")
                                          + ("-nomerge" if args.no_merge else ""))
        if args.evaluate is None:
            return train_folder(task, out, args)
        if not args.evaluate.is_dir():
            raise RelayError(f"run folder {args.evaluate} "
                             + ("is a file, not a folder" if args.evaluate.exists() else "does not exist"))
        graph = load_graph(task, args.evaluate)  # --evaluate DIR
        print_summary(summary(task, graph, evaluate(task, graph, args.seed + 7), args.seed, None, args.evaluate))
        return 0
    except RelayError as e:
        print(f"relay.py: error: {e}", file=sys.stderr)
        return 2
    except (NonFiniteError, KeyboardInterrupt) as e:
        print(f"relay.py: stopped: {e}; " if isinstance(e, NonFiniteError) else "\nrelay.py: interrupted; ",
              end=saved_nodes(out, argv) + "\n", file=sys.stderr)
        return 1 if isinstance(e, NonFiniteError) else 130

def saved_nodes(out: Path, argv: list[str]) -> str:
    """What an interrupted training run left in `out`, and the command that continues it."""
    try:
        n = len(json.loads((out / "graph.json").read_text())["nodes"])
    except (OSError, ValueError, KeyError, TypeError):
        n = 0
    if not n:
        return f"no node had finished, nothing is saved in {out}; run the same command to start again"
    again = [a for a in argv if a != "--resume"] + ([] if "--out" in argv else ["--out", str(out)]) + ["--resume"]
    return f"{n} finished node{'s' * (n != 1)} saved in {out}; continue with: python relay.py {shlex.join(again)}"

def train_folder(task: Task, out: Path, args) -> int:
    """Learn the graph into the run folder `out` (or resume it), evaluate it, write summary.json."""
    t0 = time.perf_counter()
    if not args.resume and (out / "graph.json").exists():
        raise RelayError(f"{out} already holds a trained graph; pass --resume to continue it or --out to start anew")
    if args.resume and not out.is_dir():
        raise RelayError(f"--resume: there is no run folder {out}; drop --resume to start a new run there")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RelayError(f"--out {out} is a file, not a run folder" if out.is_file() else
                         f"--out {out}: cannot create the run folder ({e.strerror})") from None
    mode = args.mode or task.mode
    graph = learn_relay_networks(task, out, args.seed, args.resume, args.max_nodes, mode=mode, chains=args.chains,
                                 merge=not args.no_merge)
    s = summary(task, graph, evaluate(task, graph, args.seed + 7), args.seed,
                None if args.resume else time.perf_counter() - t0, out)
    s.update(method=mode.upper(), **({} if args.chains is None else {"merge": not args.no_merge}))
    write_atomic(out / "summary.json", json.dumps(s, indent=1))  # last: a readable one means the run ended
    print_summary(s)
    print(f"graph and summary saved in {out}/; pictures: python experiments/render.py {shlex.quote(args.task)} {out}")
    return 0

def get_task(spec: str) -> Task:
    """A built-in task by name, or FILE.py[:NAME] (NAME, default `task`: a Task or a function returning one)."""
    if spec in TASKS:
        return TASKS[spec]()
    file, _, name = spec.partition(":")
    if not file.endswith(".py"):
        raise RelayError(f"unknown task {spec!r}: choose from {', '.join(sorted(TASKS))}, or give FILE.py[:NAME]")
    if not Path(file).is_file():
        raise RelayError(f"task file {file} does not exist")
    module_spec = importlib.util.spec_from_file_location(Path(file).stem, file)
    module = importlib.util.module_from_spec(module_spec)
    try:
        module_spec.loader.exec_module(module)
    except Exception as e:
        raise RelayError(f"task file {file} does not import: {type(e).__name__}: {e}") from None
    obj = getattr(module, name or "task", None)
    task = obj() if callable(obj) and not isinstance(obj, Task) else obj
    if not isinstance(task, Task):
        raise RelayError(f"{file} has no Task named {name or 'task'!r} (a relay.Task or a function returning one)")
    return task

# ---- Tasks, as data: cartpole swing-up (Appendix B.1), planar robots (B.2-B.4), humanoid (B.5) ---
def cartpole_task() -> Task:
    pi, wide, one_sided = math.pi, np.array([0.3, 0.8, 0.5, 1.5]), np.array([0.3, 0.2, 0.5, 0.5])
    return Task(
        name="cartpole", make_env=lambda **kw: gym.make("RelayCartpoleSwingUp-v0", disable_env_checker=True, **kw),
        obs_of_state=envs.CartpoleSwingUp.observation_of_state, constraint=envs.CartpoleSwingUp.constraint,
        # state [x, theta, x_dot, theta_dot]; theta = 0 upright, pi hanging
        mu_rho=np.array([0.0, pi, 0.0, 0.0]), sigma_rho=np.full(4, 0.05),
        # wide: a node's good zone lies inside the region it trained on, so rho_k's width sets Eq. 3's reach
        mu_rho0=np.zeros(4), sigma_rho0=wide, sigma_node=wide,
        # |x| <= 0.5: otherwise Eq. 3 lowers V most cheaply by pushing the cart towards the track end
        state_low=np.array([-0.5, -4.0, -5.0, -10.0]), state_high=np.array([0.5, 4.0, 5.0, 10.0]),
        root_termination=lambda obs: obs[:, 1] < 0.0,  # pole below horizontal (Appendix B.1)
        # success: on the track at the time limit, the pole within ~18 deg of upright for the last 1 s
        success=lambda obs, failed: not failed and len(obs) > 50 and bool(np.all(obs[-50:, 1] > 0.95)),
        schedule=Schedule(root_steps=200_000, node_steps=300_000, node_success=0.85), angles=(1,),
        # MANUAL mode (--mode manual, the paper's MANUAL baseline): upright -> horizontal -> hanging
        subtasks=[Subtask(np.array([0.0, a, 0.0, 0.0]), wide, p) for a, p in ((0.0, None), (pi / 2, 0), (pi, 1))],
        # Alg. 2 (--chains 2): the roots lean right (theta < 0: towards +x) and left, one-sided: zones on their side
        alg2=Alg2(roots=[(np.array([0.0, -0.5, 0.0, 0.0]), one_sided), (np.array([0.0, 0.5, 0.0, 0.0]), one_sided)]))

def robot_task(name: str, env_id: str, cls, start: str, **overrides) -> Task:
    """A PlanarRobot task: rho = the named start with small noise, rho_0 = standing with wider noise;
    states [x, y, theta, q, x_dot, y_dot, theta_dot, q_dot], x fixed at 0 (nothing depends on it)."""
    n, starts = len(cls.links) - 1, cls.named_starts()
    q_lo, q_hi = np.array([link.limits for link in cls.links[1:]]).T
    def per_entry(y, theta, q, v, omega, q_dot):  # a vector over the state layout, x entry 0
        return np.array([0.0, y, theta, *[q] * n, v, v, omega, *[q_dot] * n])
    wider, lean = per_entry(0.0, 0.1, 0.1, 0.2, 0.5, 0.5), per_entry(0.0, 0.15, 0.0, 0.0, 0.0, 0.0)
    return configured(Task(
        # T, every node (ours): a fall once up ends the episode; it is the success rule's failure
        name=name, make_env=lambda **kw: gym.make(env_id, disable_env_checker=True, fall_termination=True, **kw),
        obs_of_state=cls.observation_of_state, constraint=cls.resting_constraint, valid_state=cls.valid_state,
        mu_rho=starts[start], sigma_rho=per_entry(*[0.005] * 6), mu_rho0=starts["standing"], sigma_rho0=wider,
        # gamma 0.998: V looks ~500 steps (4 s) ahead, not ~1 s; a robot can fall seconds after a hand-over
        sigma_node=per_entry(0.0, 0.2, 0.2, 0.3, 1.0, 1.0), ppo=PPOConfig(gamma=0.998),
        state_low=np.array([0.0, 0.0, -math.pi, *q_lo, -3.0, -3.0, -10.0, *[-15.0] * n]),
        state_high=np.array([0.0, 2.0, math.pi, *q_hi, 3.0, 3.0, 10.0, *[15.0] * n]),
        root_termination=lambda obs: cls.root_failed(np.hstack([np.zeros((len(obs), 1)), obs])),
        success=cls.success_rule(), measures={"distance": cls.forward_distance, "time_up": cls.time_up},
        schedule=Schedule(root_steps=600_000, node_steps=1_500_000, node_success=0.8, node_eval_every=25,
                          node_eval_episodes=16, max_nodes=5, success_target=0.8),
        # Alg. 2 (--chains 2, the paper's hopper): the first root leans back (theta > 0), the second forward
        alg2=Alg2(roots=[(starts["standing"] + lean, wider), (starts["standing"] - lean, wider)])), **overrides)

def humanoid_task() -> Task:
    """Humanoid walks (B.5), MANUAL: node 0 with the lean phi held by the sagittal plane (envs.LateralHumanoid's
    `plane`); node 1 under the real physics from where node 0 leaves its zone, with phi's std at least 0.15 rad."""
    cls, lean = envs.LateralHumanoid, {"mu_rho": (0, 0), "sigma_rho": (0.005, 0.005), "mu_rho0": (0, 0), "sigma_rho0":
            (0.01, 0.05), "sigma_node": (0.05, 0.2), "state_low": (-0.5, -5.0), "state_high": (0.5, 5.0)}  # [phi, phi']
    task = robot_task("humanoid", "RelayLateralHumanoid-v0", envs.PlanarHumanoid, "standing", switching="any",
                      mode="manual", root_steps=1_500_000, node_steps=1_500_000, success_target=0.9)
    lean = {name: np.r_[getattr(task, name), entries] for name, entries in lean.items()}
    # rho_1 (`zone_exits`) floors phi's std: exits lie on both sides, and their mean phi ~ 0 is inside node 0's zone
    return dataclasses.replace(task, **lean, success=cls.success_rule(), measures={"distance": cls.forward_distance,
        "time_up": cls.time_up}, subtasks=[Subtask(lean["mu_rho0"], lean["sigma_rho0"], None, {"plane": True}),
                                           Subtask(None, np.r_[task.sigma_rho0, 0.15, 0.5], 0)],
        root_termination=lambda obs: cls.root_failed(np.hstack([np.zeros((len(obs), 1)), obs])))

TASKS: dict[str, Callable[[], Task]] = {
    "cartpole": cartpole_task, "hopper": lambda: robot_task("hopper", "RelayHopper-v0", envs.Hopper, "supine"),
    "walker-push": lambda: robot_task("walker-push", "RelayWalker2D-v0", envs.Walker2D, "pushed", success_target=0.9,
                                      node_success=0.9, root_steps=1_500_000),  # bar = goal (README: "A node is done")
    "walker": lambda: robot_task("walker", "RelayWalker2D-v0", envs.Walker2D, "supine"), "humanoid": humanoid_task,
}

if __name__ == "__main__":
    sys.modules.setdefault("relay", sys.modules[__name__])  # a user's task file imports this module, not a copy
    sys.exit(main())
