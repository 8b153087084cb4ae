"""Relay networks: Kumar, Ha, Liu, "Expanding Motor Skills using Relay Networks", CoRL 2018.

A hard motor skill (swing a cartpole up from hanging) is learned as a graph of small
PPO policies. The root policy solves an easy version that starts near the goal (rho_0);
each next policy starts further away, at a start distribution rho_{k+1} found by a
constrained optimisation over its parent's value function (Eq. 3), and is rewarded for
reaching states the parent's value function calls good, where control is handed over
(Eq. 4). The file follows the paper's order:

    Task ............. the MDP and the user's choices, as data
    the graph ........ Node: rho_k, and the edge pi_k, V_k, V-bar_k to the parent; the good zone
    Alg. 3 ........... compute_threshold, set_threshold (V-bar by an exhaustive 1-D split)
    Eq. 3 ............ next_mu_rho (scipy SLSQP, torch autograd Jacobians), Appendix D's w,
                       solve_eq3 (Alg. 1 line 12: from the node's zone, trust test included)
    Eq. 4 ............ relay_hook (hand-over termination and bonus alpha * V_parent)
    PolicySearch ..... train_node (PPO, the additional value regression, Alg. 3)
    Alg. 1 ........... alg1; MANUAL mode, learn_manual (Task.subtasks instead of Eq. 3)
    Alg. 2 ........... learn_multi_relay_networks (chains, D_KL merge)
    execution ........ execute (start at the node of highest V, hand over to parents;
                       non-parent switching; NR's "max" rule), rollout_node (one node under T_k)
    checkpoints, CLI . python relay.py TASK [--out DIR] [--seed N] [--resume] [--evaluate DIR]
    tasks ............ cartpole (Appendix B.1), hopper and walkers (B.2-B.4), humanoid (B.5)

The paper's experiments live beside the method, in experiments/: baselines.py (ONE, NR,
CL, testing curves, alpha and size sweeps, confusion matrices), render.py (rollout plots,
the graph's picture, a GIF), seeds.py (seed sweeps).

Units: every V here is in the units of the true discounted return (ppo.Agent.value),
which is what Eq. 3, Eq. 4 and Alg. 3 compare against.
"""


from __future__ import annotations

import os

for _blas in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    # BLAS on one thread, set before numpy loads it: SLSQP's Eq. 3 answer differs in its last
    # bits with the thread count, and a seed then trains another graph on another machine
    os.environ.setdefault(_blas, "1")

import argparse
import copy
import dataclasses
import functools
import json
import math
import shlex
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
def reset_to_state(env: gym.Env, state: np.ndarray, seed: int | None = None):
    """Install `state` in `env` at reset (the interface of envs.py); returns the observation."""
    return env.reset(seed=seed, options={"state": state})[0]


@dataclass
class Subtask:
    """A node given by the user instead of by Eq. 3 (MANUAL mode): its start distribution
    rho_k = N(mu, diag(sigma^2)), its parent (None: a root), the env options it trains under
    (e.g. a constraint that is switched on for it only) and its PPO budget (None: the task's)."""
    mu: np.ndarray
    sigma: np.ndarray
    parent: int | None
    env_kwargs: dict = field(default_factory=dict)
    steps: int | None = None


@dataclass
class Schedule:
    """When PolicySearch and Alg. 1 stop, and how they check (the paper gives no numbers: ours)."""
    root_steps: int = 200_000  # PPO budget of the root (an upper bound: see node_success)
    node_steps: int = 300_000  # PPO budget of every later node
    node_success: float = 0.9  # a node is done when its chain succeeds this often from rho_k, twice in a row
    node_eval_every: int = 5  # PPO updates between those checks
    node_eval_episodes: int = 32
    check_success: Callable[[np.ndarray, bool], bool] | None = None  # the success of those checks (None: Task.success)
    min_steps: int = 0  # no early stop of a node before this many samples
    patience: int | None = None  # also stop a node after this many checks without a better chain success (from min_steps on)
    node_tries: int = 1  # our addition: a node k >= 1 that ends not done is retrained afresh, up to this many runs
    success_target: float = 0.95  # Alg. 1 line 10: "the graph succeeds from rho"
    max_nodes: int = 6
    keep_best: bool = True  # our addition: Alg. 1 (auto mode, one chain) hands out the best graph it checked
    graph_patience: int | None = 2  # our addition: Alg. 1 stops after this many nodes in a row left it worse than its best
    eval_episodes: int = 100  # rollouts from rho of Alg. 1's line-10 check and of the final evaluation
    threshold_samples: int = 100  # M of Alg. 3
    regression_episodes: int = 64  # rollouts for the additional value regression
    confusion_episodes: int = 0  # > 0: record Fig. 3c/d confusion matrices for every node (extra rollouts)


@dataclass
class Alg2:
    """Multiple chains (Alg. 2, Appendix A)."""
    roots: list = field(default_factory=list)  # (mu, sigma) of each chain's rho_0, in order
    merge_epsilon: float = 0.5  # line 16: merge when D_KL(rho_N~ || rho_{k+1}) < epsilon, see `kl_gaussians`
    edge_choice: str = "value"  # a merged node picks an edge by "value" (highest V) or at "random"
    start_rule: str = "value"  # execution's first node: "value" (paper) or "zone" (ours), see `start_nodes`
    direction: Callable[[np.ndarray], str] | None = None  # which way an episode (T+1, obs_dim) went, per chain


@dataclass
class Task:
    """Everything the algorithm needs to know about a problem. Adding a task adds one of these.

    States s are the env's full physical state (what `reset_to` installs); observations are
    what the policies see, `obs_of_state(s, xp)` maps one to the other with numpy (xp=np) or
    differentiably with torch (xp=torch) for Eq. 3. Standard deviations are per state entry
    (the Gaussians are diagonal).
    """
    name: str
    make_env: Callable[..., gym.Env]  # make_env(**env_kwargs): the task's env (default kwargs: the original task)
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
    root_termination: Callable[[np.ndarray], np.ndarray] | None = None  # T_0's extra failure, on obs (B, obs_dim)
    reset_to: Callable = reset_to_state  # (env, state, seed) -> obs
    angles: tuple = ()  # state entries that are angles: differences wrapped to [-pi, pi) (Eq. 3, Alg. 2's KL)
    alpha: float = 30.0  # Eq. 4 relay bonus weight (paper: 30 in every experiment)
    trust_z: float = 4.0  # our addition: zones and Eq. 3 (solve_eq3) hold only states within this many std of the node's data
    ppo: PPOConfig = field(default_factory=PPOConfig)
    schedule: Schedule = field(default_factory=Schedule)
    subtasks: list[Subtask] | None = None  # MANUAL mode: the nodes, in training order
    mode: str = "auto"  # "auto": Alg. 1 with Eq. 3; "manual": train `subtasks`
    switching: str = "parent"  # execution: "parent" (to the parent only), "any" (also non-parent), "max" (NR)
    alg2: Alg2 = field(default_factory=Alg2)
    measures: dict = field(default_factory=dict)  # name -> fn(episode observations (T+1, obs_dim)) -> float, reported

    def sample_states(self, mu, sigma, n: int, rng: np.random.Generator) -> np.ndarray:
        """n states from N(mu, diag(sigma^2)), clipped to the state box (and made physically
        valid where the task says how), (n, d)."""
        s = np.clip(mu + sigma * rng.standard_normal((n, len(mu))), self.state_low, self.state_high)
        return s if self.valid_state is None else self.valid_state(s)

    def difference(self, a, b, xp=np):
        """a - b with the angle entries wrapped to [-pi, pi): a pendulum at theta = pi and at
        -pi is one pose (numpy, or differentiable torch with xp=torch)."""
        d = a - b
        if not self.angles:
            return d
        mask = np.zeros(len(self.mu_rho), bool)
        mask[list(self.angles)] = True
        if xp is np:
            return np.where(mask, np.arctan2(np.sin(d), np.cos(d)), d)
        return torch.where(torch.as_tensor(mask), torch.atan2(torch.sin(d), torch.cos(d)), d)


def configured(task: Task, **changes) -> Task:
    """A copy of `task` with fields changed by name, a field of Task, Task.schedule or Task.alg2
    (e.g. configured(task, alpha=10, root_steps=1000)); TypeError for a name none of them has."""
    groups = {"schedule": task.schedule, "alg2": task.alg2}
    inner = {g: {k: changes.pop(k) for k in list(changes) if k in obj.__dataclass_fields__} for g, obj in groups.items()}
    return dataclasses.replace(task, **changes, **{g: dataclasses.replace(groups[g], **c) for g, c in inner.items() if c})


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
    t0: bool = False  # trained under the root's T_0 (Alg. 1's root; not the ONE baseline)
    zone: np.ndarray | None = None  # Alg. 3's sampled starts with V_k > V-bar_k: Eq. 3's search starts
    env_kwargs: dict = field(default_factory=dict)  # env options pi_k trained under (MANUAL subtasks)
    confusion: dict | None = None  # Fig. 3c/d confusion matrices, when task.schedule.confusion_episodes > 0
    chain: int = 0  # Alg. 2: the chain i this node (or edge) was trained in
    edge_of: int | None = None  # Alg. 2 merge: this entry is a second edge of node edge_of (starts from its rho)
    check: float | None = None  # Alg. 1 line 10: success from rho of the graph (chain) ending at this node
    done: bool | None = None  # its checks from rho_k reached the bar twice in a row (else: budget or patience ended it)
    node_check: float | None = None  # the check from rho_k of the policy it kept (None: never checked)
    tries: int = 1  # PolicySearch runs it took (Schedule.node_tries); samples and seconds count them all
    alg3: dict | None = None  # Alg. 3's labelled starts {"starts", "start_obs", "good", "R_bar"}: V-bar of a refitted V


def _uses_t0(node: Node) -> bool:
    return node.parent is None and node.t0


def value(node: Node, obs: np.ndarray) -> np.ndarray:
    """V_k of raw observations (B, obs_dim) -> (B,), true return units."""
    with torch.no_grad():
        return node.agent.value(obs).numpy().astype(np.float64)


def in_zone(task: Task, node: Node, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The good zone {V_k(s) > V-bar_k} (B,) bool, and V_k (B,).

    Two refinements, both because V_k is only known where pi_k has been: a state where
    the root's own T_0 would end its episode is outside the root's zone (the value of a
    terminal state is 0); and (our addition, every task) so is a state with any observation
    entry more than task.trust_z standard deviations from the mean of what node k trained on
    (its observation normaliser). Without the second, children learn to hand over in states
    V_parent overrates, far outside what the parent ever saw.
    """
    v = value(node, obs)
    zone = v > node.v_bar
    if _uses_t0(node) and task.root_termination is not None:
        zone &= ~np.asarray(task.root_termination(obs), bool)
    zone &= np.abs(obs_z(node, obs)).max(-1) <= task.trust_z
    return zone, v


def obs_z(node: Node, obs, xp=np):
    """Observations in std of what node k trained on (its observation normaliser), for the
    zone's trust test; numpy, or differentiable torch with xp=torch (Eq. 3)."""
    rms = node.agent.obs_rms
    mean, var = (rms.mean.numpy(), rms.var.numpy()) if xp is np else (rms.mean, rms.var)
    return (obs - mean) / xp.sqrt(var + 1e-8)


def depth(graph: list[Node], k: int) -> int:
    """Hand-overs from node k to its root (0 for a root)."""
    n = 0
    while graph[k].parent is not None:
        k, n = graph[k].parent, n + 1
    return n


# ---- Alg. 3 ComputeThreshold, with the classifier an exhaustive 1-D split (a decision stump) ---
def best_split(v: np.ndarray, good: np.ndarray) -> float:
    """Threshold V-bar maximising the accuracy of "V > V-bar" as a predictor of `good`.

    Sorts the values and scores every split between distinct neighbours (and below all,
    above all) in O(M log M). Ties in accuracy go to the highest threshold: the most
    conservative good zone.
    """
    order = np.argsort(v, kind="stable")
    v, y = np.asarray(v, float)[order], np.asarray(good, bool)[order]
    M = len(v)
    # split j: samples [0, j) predicted bad, [j, M) predicted good
    bad_before = np.concatenate([[0], np.cumsum(~y)])
    good_from = y.sum() - np.concatenate([[0], np.cumsum(y)])
    correct = bad_before + good_from  # (M + 1,)
    valid = np.ones(M + 1, bool)
    valid[1:M] = v[1:] > v[:-1]  # equal neighbours cannot be separated
    j = int(np.flatnonzero(valid & (correct == correct[valid].max()))[-1])
    if j == 0:
        return float(np.nextafter(v[0], -np.inf))
    if j == M:
        return float(v[-1])
    return float((v[j - 1] + v[j]) / 2)


def compute_threshold(task: Task, graph: list[Node], k: int, seed: int) -> dict:
    """Alg. 3 for node k, lines 3-13: M starts from 1.5 Sigma_k, rolled out under T_k and
    labelled good or bad by their returns; `set_threshold` does line 14."""
    node = graph[k]
    rng = np.random.default_rng(seed)
    starts = task.sample_states(node.mu, math.sqrt(1.5) * node.sigma, task.schedule.threshold_samples, rng)  # line 3
    ro = rollout_node(task, graph, k, starts, seed)  # line 4
    R = ro.discounted  # line 5: R_i = J(tau_i)
    # line 6; if every rollout failed (a node that did not learn), we fall back to the mean
    # of all returns so that "good" still means "better than average" (not in the paper)
    R_bar = R[~ro.failed].mean() if not ro.failed.all() else R.mean()
    good = R > R_bar  # lines 7-13
    return {"R_bar": float(R_bar), "good": good, "starts": starts, "start_obs": ro.start_obs}


def set_threshold(task: Task, node: Node, th: dict) -> None:
    """Alg. 3 line 14 for V_k as it is now: V-bar_k = the best split of V_k(s_i) against the
    labels `th` holds (compute_threshold's), the good zone's sampled starts (Eq. 3 searches
    from them) and Appendix D's w."""
    if th is None:
        raise RelayError("a node saved without Alg. 3's labelled starts cannot be a parent here; train it again")
    v = value(node, th["start_obs"])
    node.v_bar = best_split(v, th["good"])
    node.zone = th["starts"][v > node.v_bar]
    node.w = appendix_d_w(v[th["good"]] if th["good"].any() else v, node.mu, task.mu_rho, task.difference)
    node.alg3 = th


# ---- Eq. 3: mu_rho_k = argmin_s V_{k-1}(s) + w ||s - mu_rho||^2  s.t. V_{k-1}(s) >= V-bar, C(s) >= 0 ---
def appendix_d_w(v_good: np.ndarray, mu_k: np.ndarray, mu_rho: np.ndarray, difference=np.subtract) -> float:
    """Appendix D: w makes w ||s - mu_rho||^2 as large as V on successful states near rho_k.

    Our rule: w = mean |V_k(s_i)| over the starts Alg. 3 labelled good, divided by
    ||mu_k - mu_rho||^2, so at the search's start both terms of Eq. 3 are equal.
    `difference`: s - mu_rho (Task.difference wraps angles).
    """
    d2 = float(np.sum(difference(mu_k, mu_rho) ** 2))
    return float(np.mean(np.abs(v_good))) / max(d2, 1e-8)


def next_mu_rho(V: Callable[[torch.Tensor], torch.Tensor], v_bar: float, x0: np.ndarray, mu_rho: np.ndarray,
                w: float, constraint: Callable | None = None, bounds=None,
                difference: Callable | None = None) -> tuple[np.ndarray, dict]:
    """Solve Eq. 3 with scipy SLSQP, Jacobians by torch autograd.

    V maps a state tensor (d,) to a scalar tensor; constraint maps (d,) to (m,), >= 0 valid.
    difference(s, mu_rho, torch): the s - mu_rho of ||s - mu_rho||^2 (default plain; a task
    with angles wraps them, else theta = -pi would be 2 pi away from a hanging mu_rho = pi).
    x0 is one start (d,) or several (n, d): SLSQP is local, so we run it from each and keep
    the feasible answer with the lowest objective (the argmin of Eq. 3 is global). The
    objective is divided by |V-bar| + 1 so SLSQP sees numbers near 1 whatever the scale of
    the returns (the argmin is unchanged).
    """
    scale = abs(v_bar) + 1.0
    mu_t = torch.as_tensor(mu_rho, dtype=torch.float64)
    difference = difference or (lambda a, b, xp: a - b)

    def with_grad(fn):  # x -> (fn(x), its gradient or Jacobian), the last answer cached
        last = {}           # (SLSQP asks for a constraint's value and Jacobian at the same x)

        def f(x):
            key = np.asarray(x, float).tobytes()
            if key in last:
                return last[key]
            s = torch.tensor(x, dtype=torch.float64, requires_grad=True)
            y = fn(s)
            if y.ndim == 0:
                (g,) = torch.autograd.grad(y, s)
                out = float(y.detach()), g.numpy()
            else:  # all rows in one batched backward pass (the same numbers as row by row)
                (jac,) = torch.autograd.grad(y, s, grad_outputs=torch.eye(len(y), dtype=y.dtype),
                                             is_grads_batched=True)
                out = y.detach().numpy(), jac.numpy()
            last.clear()
            last[key] = out
            return out
        return f

    objective = with_grad(lambda s: (V(s) + w * (difference(s, mu_t, torch) ** 2).sum()) / scale)
    v_con = with_grad(lambda s: (V(s) - v_bar) / scale)  # V_{k-1}(s) >= V-bar_{k-1}
    cons = [{"type": "ineq", "fun": lambda x: v_con(x)[0], "jac": lambda x: v_con(x)[1]}]
    if constraint is not None:
        c_fn = with_grad(lambda s: constraint(s, torch))  # C(s) >= 0
        cons.append({"type": "ineq", "fun": lambda x: c_fn(x)[0], "jac": lambda x: c_fn(x)[1]})

    def violation(x):  # 0 when every constraint holds (to 1e-6 in scaled units)
        return max(0.0, max(-float(np.min(c["fun"](x))) for c in cons) - 1e-6)

    best = None
    for start in np.atleast_2d(np.asarray(x0, float)):
        res = scipy.optimize.minimize(objective, start, jac=True, method="SLSQP", constraints=cons,
                                      bounds=bounds, options={"maxiter": 500, "ftol": 1e-6})
        key = (violation(res.x), float(objective(res.x)[0]))
        if best is None or key < best[0]:
            best = (key, res, start)
    (viol, obj), res, start = best
    info = {"success": bool(res.success) and viol == 0.0, "message": str(res.message), "nit": int(res.nit),
            "starts": len(np.atleast_2d(x0)), "v": float(V(torch.as_tensor(res.x)).detach()),
            "objective_start": float(objective(start)[0] * scale), "objective_end": obj * scale}
    return res.x, info


def value_of_state(task: Task, node: Node) -> Callable[[torch.Tensor], torch.Tensor]:
    """V_k as a differentiable function of the state, through task.obs_of_state."""
    def V(s):
        return node.agent.value(task.obs_of_state(s, torch).float()[None])[0].double()
    return V


def eq3_starts(task: Task, node: Node, n: int = 8) -> np.ndarray:
    """Starting points of Eq. 3's search: mu_k and the n - 1 members of node k's sampled
    good zone closest to mu_rho, (<= n, d)."""
    zone = node.zone if node.zone is not None and len(node.zone) else np.zeros((0, len(node.mu)))
    nearest = zone[np.argsort(np.sum(task.difference(zone, task.mu_rho) ** 2, axis=1))[:n - 1]]
    return np.vstack([node.mu[None], nearest])


def trust_constraint(task: Task, node: Node) -> Callable:
    """The zone's trust test of `in_zone` as C(s) >= 0 for Eq. 3: every observation entry
    within task.trust_z std of what node k trained on, 2 * obs_dim linear constraints
    trust_z -/+ z(s) >= 0."""
    def constraint(s, xp=torch):
        z = obs_z(node, task.obs_of_state(s, xp), xp)
        return torch.cat([task.trust_z - z, task.trust_z + z])
    return constraint


def solve_eq3(task: Task, node: Node) -> tuple[np.ndarray, dict]:
    """Alg. 1 line 12: mu_rho_{k+1} by Eq. 3 over node k's good zone, searched from
    `eq3_starts`, under the task's C(s) and state box.

    Eq. 3's "V_k(s) >= V-bar_k" stands for "s is in node k's zone", so the answer must also
    pass the zone's trust test (`trust_constraint`): V_k is only known where pi_k has been, and
    a root trained standing can rate lying flat, far from its data, above V-bar_0. We solve
    with C(s) first and again with the trust test added only when that answer fails it: a
    constraint the argmin already meets leaves it where it is."""
    solve = functools.partial(next_mu_rho, value_of_state(task, node), node.v_bar, eq3_starts(task, node),
                              task.mu_rho, node.w, bounds=list(zip(task.state_low, task.state_high)),
                              difference=task.difference)
    mu, info = solve(constraint=task.constraint)
    trust = trust_constraint(task, node)
    info["trust_resolved"] = float(trust(torch.as_tensor(mu)).min()) < 0.0
    if info["trust_resolved"]:
        parts = [c for c in (task.constraint, trust) if c is not None]
        mu, info = solve(constraint=lambda s, xp=torch: torch.cat([c(s, xp) for c in parts]))
        info["trust_resolved"] = True
    return mu, info


# ---- Eq. 4: relay objective. T_{k+1} = T + (V_k(s) > V-bar_k); bonus alpha * V_k(s_tf) on hand-over ---
def relay_hook(task: Task, graph: list[Node], k: int):
    """The PPO step hook of node k: next observations (B, obs_dim) -> (terminate, bonus).

    Root: terminate on T_0's extra condition, no bonus. Others: hand over when the state
    enters the parent's zone, V_parent > V-bar_parent (Alg. 1 line 11) and pay alpha * g(s_tf) with
    g = V_parent(s_tf) (Eq. 4; we add it to the last step's reward, i.e. discounted by
    gamma^t of that step).
    """
    parent = graph[k].parent
    if parent is None:
        def root_hook(obs):
            if _uses_t0(graph[k]) and task.root_termination is not None:
                end = np.asarray(task.root_termination(obs), bool)
            else:
                end = np.zeros(len(obs), bool)
            return end, np.zeros(len(obs))
        return root_hook
    p = graph[parent]

    def hook(obs):
        handed, v = in_zone(task, p, obs)
        return handed, np.where(handed, task.alpha * v, 0.0)
    return hook


def require_positive_bonus(parent: Node) -> None:
    """Eq. 4 pays alpha * V_parent(s_tf) for a hand-over into the parent's zone V_parent >
    V-bar_parent, and nothing for a failure: the bonus must be a reward, so V-bar_parent > 0.
    With returns below 0 it is a penalty and children learn to avoid the hand-over (the
    paper's tasks all have rewards >= 0), so such a task is refused, with what to change."""
    if not parent.v_bar > 0:
        raise RelayError(f"Eq. 4's relay bonus alpha * V needs returns above 0, but V-bar of the parent node is "
                         f"{parent.v_bar:.3g}: shift the task's rewards up by a constant so that every step's "
                         "reward is >= 0 (e.g. gymnasium.wrappers.TransformReward) and train again")


# ---- PolicySearch (Alg. 1 lines 5, 14), the additional value regression, ComputeThreshold (6, 15) ---
class StartFrom(gym.Wrapper):
    """Starts every episode from a state drawn from N(mu, diag(sigma^2)) (a node's rho_k)."""

    def __init__(self, env: gym.Env, task: Task, mu: np.ndarray, sigma: np.ndarray):
        super().__init__(env)
        self.task, self.mu, self.sigma = task, mu, sigma
        self.rng = np.random.default_rng()

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        s = self.task.sample_states(self.mu, self.sigma, 1, self.rng)[0]
        return self.task.reset_to(self.env, s, seed), {}


def check_rate(task: Task, ro: Rollouts) -> float:
    """The success rate of a node's check (its chain from rho_k): task.schedule.check_success on each
    episode, or task.success (ro.success) when the task sets none. Alg. 1's line-10 check from
    rho and every reported result use task.success."""
    if task.schedule.check_success is None:
        return float(ro.success.mean())
    return float(np.mean([task.schedule.check_success(o, bool(f)) for o, f in zip(ro.obs, ro.failed)]))


def node_seed(seed: int, k: int) -> int:
    """Every node has its own seed, so a resumed run trains exactly what it would have."""
    return seed * 1000 + 17 * k + 1


def one_torch_thread(fn):
    """Run `fn` with torch on one thread, then give the caller back its setting: the policies
    are small, and one thread is as fast as two (benchmark/ppo_vs_sb3.py) while several runs
    side by side stop fighting over cores. The CLI and the library calls get the same speed."""
    @functools.wraps(fn)
    def on_one_thread(*args, **kwargs):
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return fn(*args, **kwargs)
        finally:
            torch.set_num_threads(threads)
    return on_one_thread


def snapshot(node: Node) -> tuple:
    """pi_k, V_k (with their normalisers) and the threshold, zone and w of V_k: a node as it is now."""
    return copy.deepcopy(node.agent.state_dict()), node.v_bar, node.zone, node.w


def restore(node: Node, snap: tuple) -> None:
    node.agent.load_state_dict(snap[0])
    node.v_bar, node.zone, node.w = snap[1:]


@one_torch_thread
def train_node(task: Task, graph: list[Node], mu: np.ndarray, sigma: np.ndarray, parent: int | None, seed: int,
               log=print, budget: int | None = None, label: str | None = None, uses_t0: bool = True,
               early_stop: bool = True, env_kwargs: dict | None = None, agent: Agent | None = None,
               hidden: tuple | None = None, on_update: Callable[[int], None] | None = None) -> Node:
    """PolicySearch (Alg. 1 lines 5/14), the additional value regression, ComputeThreshold (lines 6/15).

    The node trains, and Alg. 3 rolls it out, in task.make_env(**env_kwargs) (MANUAL
    subtasks may change the physics). `agent`: continue training this one (CL's warm start)
    instead of a fresh one of size `hidden` (default task.ppo.hidden). `on_update(samples)`
    is called after every PPO update (testing curves). Appends the node to `graph` (while
    training, so that the hook sees it) and returns it.

    Our addition: every task.schedule.node_eval_every updates the node's chain is checked from rho_k
    (`check_rate`); the node is done when two checks in a row reach the bar. A node that is
    not done keeps the policy of its best check (PPO runs peak and collapse), and its parent
    goes back to the V_parent and V-bar_parent that check ran against (see `train_policy`)."""
    t0 = time.perf_counter()
    k = len(graph)
    if parent is not None:
        require_positive_bonus(graph[parent])
    torch.manual_seed(seed)
    env_kwargs = dict(env_kwargs or {})
    env = task.make_env(**env_kwargs)
    agent = agent or Agent(env.observation_space.shape[0], env.action_space.shape[0], hidden or task.ppo.hidden,
                           task.ppo.init_log_std, task.ppo.obs_clip)
    env.close()
    node = Node(mu=np.asarray(mu, float), sigma=np.asarray(sigma, float), parent=parent, agent=agent,
                t0=uses_t0 and parent is None, env_kwargs=env_kwargs)
    graph.append(node)
    label = label or f"node {k}"
    train_policy(task, graph, seed, budget or (task.schedule.root_steps if parent is None else task.schedule.node_steps), label, log,
                 early_stop, on_update)
    # "additional regression on the value function" (paper, Analyses): fit V_k to the
    # returns of the final deterministic policy under T_k, which is what execution runs.
    rng = np.random.default_rng(seed + 3)
    starts = task.sample_states(node.mu, math.sqrt(1.5) * node.sigma, task.schedule.regression_episodes, rng)
    ro = rollout_node(task, graph, k, starts, seed + 3)
    obs, targets = regression_targets(task, node, ro)
    v_net_before = copy.deepcopy(agent.v) if task.schedule.confusion_episodes else None
    before, after = fit_value(agent, obs, targets, seed=seed)
    th = compute_threshold(task, graph, k, seed + 4)
    set_threshold(task, node, th)
    if v_net_before is not None:
        node.confusion = confusion_matrices(task, graph, k, v_net_before, th, seed + 5)
    node.seconds = time.perf_counter() - t0
    log(f"[{label}] done: {node.samples:,d} samples, {node.seconds:.0f} s; value regression mse {before:.3g} -> "
        f"{after:.3g}; Alg. 3: R-bar {th['R_bar']:.1f}, {th['good'].mean() * 100:.0f}% good, V-bar {node.v_bar:.1f}")
    return node


def train_policy(task: Task, graph: list[Node], seed: int, budget: int, label: str, log=print,
                 early_stop: bool = True, on_update: Callable[[int], None] | None = None) -> None:
    """PPO on the last node of `graph` under T_k and Eq. 4, with its checks from rho_k.

    Our addition (every task): at every check V_parent is refitted to the returns that
    followed the child's hand-overs (`refit_parent`), and V-bar_parent is recomputed for the
    refitted V from Alg. 3's own labelled starts (`set_threshold`): the zone the child hands
    over into is always the one V_parent's threshold defines. The policy kept at the end (the
    last, if the node is done at that check, else the best-checked) comes back with the
    parent as that check saw it."""
    k, node = len(graph) - 1, graph[-1]
    p = None if node.parent is None else graph[node.parent]
    # the parent's own regression data, so that fitting it to hand-over states does not make
    # it forget its own start distribution
    parent_data = None if p is None else [regression_targets(task, p, rollout_node(
        task, graph, node.parent, task.sample_states(p.mu, math.sqrt(1.5) * p.sigma, task.schedule.regression_episodes,
                                                     np.random.default_rng(seed + 6)), seed + 6))]
    fns = [lambda: StartFrom(task.make_env(**node.env_kwargs), task, node.mu, node.sigma) for _ in range(task.ppo.n_envs)]
    ppo = PPO(fns, task.ppo, agent=node.agent, step_hook=relay_hook(task, graph, k), seed=seed)
    ended_by = "hand-over" if p is not None else "T0-end" if node.t0 else ""
    rho_name = f"rho_{k}" if node.t0 or p is not None else "rho"
    eval_rng = np.random.default_rng(seed + 1)
    best = {"rate": -1.0, "update": 0, "from": 0, "snap": None}  # the best-checked policy so far
    last = {"rate": -1.0, "update": -1, "snap": None, "streak": 0, "final": 0}  # the last check; the last update

    def callback(info):
        if on_update is not None:
            on_update(info["samples"])
        last["final"] = info["update"]
        line = progress_line(label, info, ended_by)
        if info["update"] % task.schedule.node_eval_every:
            if info["update"] % 5 == 0:
                log(line)
            return False
        starts = task.sample_states(node.mu, node.sigma, task.schedule.node_eval_episodes, eval_rng)
        ro = execute(task, graph, starts, seed + 2, start_node=k, env_kwargs=node.env_kwargs)  # in its own physics
        rate = check_rate(task, ro)
        last.update(rate=rate, update=info["update"], snap=(snapshot(node), None if p is None else snapshot(p)),
                    streak=last["streak"] + 1 if rate >= task.schedule.node_success else 0)
        log(f"{line}  chain success from {rho_name} {100 * rate:5.1f}%" + _handover_calibration(task, graph, k, ro))
        if rate > best["rate"]:
            best.update(rate=rate, update=info["update"], snap=last["snap"])
        if parent_data is not None:
            refit_parent(task, graph, k, ro, parent_data, seed + info["update"])
        return early_stop and node_stops(task, info, best, last, label, log)

    try:
        ppo.learn(budget, callback)
    finally:
        ppo.close()
    node.samples = ppo.samples
    node.done = last["streak"] >= 2
    kept = last if node.done and last["update"] == last["final"] else best
    keep_checked(node, p, kept, best, last, label, log)


def progress_line(label: str, info: dict, ended_by: str) -> str:
    return (f"[{label}] update {info['update']:3d}/{info['n_updates']}  samples {info['samples']:8,d}  "
            f"return {info['mean_return']:10.1f}  "
            + (f"{ended_by:>9} {100 * info['hook_end_rate']:5.1f}%  " if ended_by else "")
            + f"{info['steps_per_s']:6.0f} steps/s")


def refit_parent(task: Task, graph: list[Node], k: int, ro: Rollouts, data: list, seed: int) -> None:
    """Our addition: V_parent learns what it gets where the child hands over (`handover_targets`
    of the check's rollouts `ro`, added to `data`), then V-bar_parent for the refitted V."""
    p = graph[graph[k].parent]
    data.append(handover_targets(task, graph, k, ro))
    X, Y = (np.concatenate(z) for z in zip(*data))
    fit_value(p.agent, X, Y, seed=seed)
    set_threshold(task, p, p.alg3)


def node_stops(task: Task, info: dict, best: dict, last: dict, label: str, log) -> bool:
    """Our addition: a node is done when two checks in a row reach task.schedule.node_success (not
    before task.schedule.min_steps), or stalls after task.schedule.patience checks without a better one."""
    if info["samples"] < task.schedule.min_steps:  # patience counts from min_steps on: one lucky early check
        best["from"] = info["update"]     # (4 of 16) must not end a node whose success is sparse
    stalled = (task.schedule.patience is not None and
               info["update"] - max(best["update"], best["from"]) >= task.schedule.patience * task.schedule.node_eval_every)
    if stalled:
        log(f"[{label}] no better chain success for {task.schedule.patience} checks: stopping")
    return last["streak"] >= 2 and info["samples"] >= task.schedule.min_steps or stalled


def keep_checked(node: Node, p: Node | None, kept: dict, best: dict, last: dict, label: str, log) -> None:
    """Our addition (keep-best per node): restore the policy of check `kept` (the last if the
    node is done there, else the best: PPO runs peak and collapse), and its parent as that
    check saw it."""
    if kept["snap"] is not None:
        restore(node, kept["snap"][0])
        if p is not None:
            restore(p, kept["snap"][1])
        if kept is best and best["update"] != last["final"]:
            log(f"[{label}] not done; keeping the policy of update {best['update']} (chain success "
                f"{100 * best['rate']:.1f}%; {100 * last['rate']:.1f}% at the last check)")
    node.node_check = None if kept["snap"] is None else kept["rate"]


def regression_targets(task: Task, node: Node, ro: Rollouts) -> tuple[np.ndarray, np.ndarray]:
    """(obs, discounted return-to-go) of every step of single-node rollouts; a rollout cut
    by the time limit is bootstrapped with V at the cut, as in training."""
    gamma, X, Y = task.ppo.gamma, [], []
    for obs, rew, failed, handed in zip(ro.obs, ro.rewards, ro.failed, ro.handed):
        g = 0.0 if failed or handed else float(value(node, obs[-1:])[0])
        out = np.zeros(len(rew))
        for t in reversed(range(len(rew))):
            g = rew[t] + gamma * g
            out[t] = g
        X.append(obs[:-1])
        Y.append(out)
    return np.concatenate(X), np.concatenate(Y)


def handover_segments(task: Task, graph: list[Node], k: int, ro: Rollouts) -> list[tuple[np.ndarray, np.ndarray]]:
    """From graph-execution rollouts `ro` that started at node k: for each rollout where k
    handed over to its parent p, (obs (n, obs_dim), discounted Eq. 4 return-to-go (n,)) of
    the steps p was in control, i.e. what V_p is meant to predict there: p's rewards, plus
    alpha * V of p's parent where p handed over in turn, or gamma * V_p where p's control was
    cut (the time limit, or a non-parent switch), or 0 at a failure."""
    p, gamma = graph[k].parent, task.ppo.gamma
    pp = graph[p].parent
    segments = []
    for obs, act, rew, failed in zip(ro.obs, ro.active, ro.rewards, ro.failed):
        tf = np.flatnonzero(act[:len(rew)] != k)
        if not len(tf) or act[tf[0]] != p:
            continue
        t = int(tf[0])
        out = np.flatnonzero(act[t:len(rew)] != p)
        end = t + int(out[0]) if len(out) else len(rew)
        if len(out) and pp is not None and act[end] == pp:  # p handed over: Eq. 4 bonus on its last step
            g = task.alpha * float(value(graph[pp], obs[end:end + 1])[0])
        elif (len(out) or not failed):  # cut by the time limit or by a non-parent switch: bootstrap
            g = gamma * float(value(graph[p], obs[end:end + 1])[0])
        else:
            g = 0.0
        y = np.zeros(end - t)
        for i in reversed(range(end - t)):
            g = rew[t + i] + (gamma * g if i < end - t - 1 else g)
            y[i] = g
        segments.append((obs[t:end], y))
    return segments


def handover_targets(task: Task, graph: list[Node], k: int, ro: Rollouts) -> tuple[np.ndarray, np.ndarray]:
    """handover_segments, concatenated: regression data for V of node k's parent."""
    segs = handover_segments(task, graph, k, ro)
    if not segs:
        return np.zeros((0, ro.obs[0].shape[1]), np.float32), np.zeros(0)
    return np.concatenate([s[0] for s in segs]), np.concatenate([s[1] for s in segs])


def _handover_calibration(task: Task, graph: list[Node], k: int, ro: Rollouts) -> str:
    """For a log line: at the states where node k handed over to its parent p, V_p against
    the return p then got. A V_p that the child exploits shows up as V far above it."""
    if graph[k].parent is None:
        return ""
    segs = handover_segments(task, graph, k, ro)
    if not segs:
        return "  no hand-over"
    p = graph[k].parent
    v = value(graph[p], np.stack([s[0][0] for s in segs]))
    return (f"  hand-over {len(segs)}/{len(ro.obs)}: V_{p} {np.mean(v):.1f} vs return after "
            f"{np.mean([s[1][0] for s in segs]):.1f}")


def confusion_matrices(task: Task, graph: list[Node], k: int, v_net_before: torch.nn.Module, th: dict,
                       seed: int) -> dict:
    """Paper Fig. 3c/d: "V_k(s) > V-bar_k" as a predictor of "the rollout from s is not
    ended by a failure condition", over task.schedule.confusion_episodes fresh single-node rollouts
    from 1.5 Sigma_k, with V before and after the additional value regression (each with its
    own Alg. 3 threshold, from the same Alg. 3 rollouts). Rows: predicted good/bad;
    columns: not failed/failed."""
    node = graph[k]
    rng = np.random.default_rng(seed)
    starts = task.sample_states(node.mu, math.sqrt(1.5) * node.sigma, task.schedule.confusion_episodes, rng)
    ro = rollout_node(task, graph, k, starts, seed)
    ok = ~ro.failed
    after_v = value(node, ro.start_obs)
    v_net_after, node.agent.v = node.agent.v, v_net_before  # V before the regression, for a moment
    try:
        before_v, before_th = value(node, ro.start_obs), value(node, th["start_obs"])
    finally:
        node.agent.v = v_net_after
    out = {}
    for name, v, v_bar in (("before", before_v, best_split(before_th, th["good"])), ("after", after_v, node.v_bar)):
        pred = v > v_bar
        m = [[int(np.sum(pred & ok)), int(np.sum(pred & ~ok))], [int(np.sum(~pred & ok)), int(np.sum(~pred & ~ok))]]
        out[name] = {"v_bar": float(v_bar), "matrix": m, "accuracy": float(np.mean(pred == ok))}
    return out


TRY_SEED = 500_009  # try r of a node trains with seed + r * TRY_SEED (try 0: the node's own seed)


def train_node_tries(task: Task, graph: list[Node], mu: np.ndarray, sigma: np.ndarray, parent: int | None,
                     seed: int, log=print, on_update_for: Callable[[int], Callable | None] | None = None,
                     **kw) -> Node:
    """Our addition (Schedule.node_tries): PolicySearch (Alg. 1 line 14) for a node k >= 1, run
    again from a fresh policy with another seed when it ends not done (its checks from rho_k
    never reached node_success twice in a row), up to task.schedule.node_tries runs in all.

    Why: whether PPO finds the hand-over at all varies from seed to seed (the walker from
    supine, README). Kept: the first try that is done, else the try with the best check from
    rho_k (the earlier of equals), with its parent's V as that try's hand-over regression left
    it (each try starts from the parent as it was before the first). The node's samples and
    seconds count every try; `on_update_for(spent)` gives each try's on_update, `spent` the
    samples of the tries before it. The root and task.schedule.node_tries = 1 train once, as train_node."""
    if parent is None or task.schedule.node_tries <= 1:
        return train_node(task, graph, mu, sigma, parent, seed, log,
                          on_update=None if on_update_for is None else on_update_for(0), **kw)
    before = snapshot(graph[parent])
    label = kw.pop("label", None) or f"node {len(graph)}"
    tries: list[tuple[Node, dict]] = []
    for r in range(task.schedule.node_tries):
        if r:
            last = tries[-1][0]
            log(f"[{label}] not done (its best check from its rho {100 * (last.node_check or 0):.1f}%): try {r + 1} of "
                f"{task.schedule.node_tries} from a fresh policy, seed {seed + r * TRY_SEED}")
            graph.pop()
            restore(graph[parent], before)
        spent = sum(n.samples for n, _ in tries)
        node = train_node(task, graph, mu, sigma, parent, seed + r * TRY_SEED, log, label=label,
                          on_update=None if on_update_for is None else on_update_for(spent), **kw)
        tries.append((node, snapshot(graph[parent])))
        if node.done:
            break
    def rank(r):  # done first, then the best check from rho_k (never checked: lowest), then the earlier
        n = tries[r][0]
        return bool(n.done), -1.0 if n.node_check is None else n.node_check, -r
    r = max(range(len(tries)), key=rank)
    node, state = tries[r]
    graph[-1] = node
    restore(graph[parent], state)
    node.samples, node.seconds = sum(n.samples for n, _ in tries), sum(n.seconds for n, _ in tries)
    node.tries = len(tries)
    if len(tries) > 1:
        log(f"[{label}] keeping try {r + 1} of {len(tries)} (check from its rho {100 * (node.node_check or 0):.1f}%, "
            f"{'done' if node.done else 'not done'}); {node.samples:,d} samples in all")
    return node


# ---- Alg. 1 LearnRelayNetworks, and MANUAL mode ----------------------------------------
class Training:
    """What Alg. 1, Alg. 2 and MANUAL share: the graph Gamma so far, its run folder, the seed,
    the log and what watches the training (a testing curve)."""

    def __init__(self, task: Task, out: Path, seed: int, log, mode: str, curve, merge: bool | None, graph: list):
        self.task, self.out, self.seed, self.log, self.mode = task, out, seed, log, mode
        self.curve, self.merge, self.graph = curve, merge, graph

    def watch(self, spent: int = 0):
        """train_node's on_update for the node about to train (spent: samples of its earlier tries)."""
        return None if self.curve is None else self.curve.watch(self.graph, sum(n.samples for n in self.graph) + spent)

    def save(self, out: Path | None = None) -> None:
        save_graph(self.task, self.graph, out or self.out, self.seed, mode=self.mode,
                   merge=None if out is not None else self.merge)

    def finished(self, chain: int) -> int:
        """Checkpoint the node just trained (Alg. 1 lines 7-8, 16-17: add node and edge), in `chain`."""
        self.graph[-1].chain = chain
        self.save()
        return len(self.graph) - 1

    def check(self, chain: list[int], name: str) -> float:
        """Alg. 1 line 10: the success rate of the graph (the chain's entries) from the original rho."""
        k = chain[-1]
        ev = evaluate(self.task, self.graph, self.seed + 100_000 + k, self.task.schedule.eval_episodes, among=chain)
        self.graph[k].check = float(ev.success.mean())
        self.save()
        self.log(f"{name} of {len(chain)} node(s): success from rho {100 * ev.success.mean():.0f}% "
                 f"(mean return {ev.returns.mean():.1f})")
        return self.graph[k].check

    def next_rho(self, k: int) -> np.ndarray:
        """Alg. 1 line 12 (Alg. 2 line 14): mu of rho_{k+1} from Eq. 3, over node k's V."""
        node = self.graph[k]
        mu, info = solve_eq3(self.task, node)
        self.log(f"Eq. 3 (w = {node.w:.3g}): mu_rho_{len(self.graph)} = {np.round(mu, 3).tolist()}  V_{k} = "
                 f"{info['v']:.1f} (V-bar {node.v_bar:.1f}), SLSQP from {info['starts']} starts: {info['message']}"
                 + (f" (re-solved inside the zone's trust region, trust_z {self.task.trust_z:g})"
                    if info["trust_resolved"] else ""))
        return mu


@one_torch_thread
def learn_relay_networks(task: Task, out: Path, seed: int = 0, resume: bool = False, max_nodes: int | None = None,
                         log=print, mode: str | None = None, curve=None, chains: int | None = None,
                         merge: bool = True) -> list[Node]:
    """Alg. 1 (mode "auto", `alg1`); MANUAL mode (`learn_manual`: the nodes' rho_k, parents and
    env options from task.subtasks instead of Eq. 3); with `chains`, Alg. 2 (Appendix A,
    `learn_multi_relay_networks`; merge=False: the same chains unmerged, the paper's Gamma').
    Checkpoints every finished node in `out` and resumes from there if asked. `curve`: an
    object whose watch(graph, samples_before) gives train_node's on_update (the testing
    curves of experiments/baselines.py). `max_nodes`: per chain. Returns the graph handed out."""
    mode = mode or task.mode
    if mode not in ("auto", "manual"):
        raise RelayError(f"mode must be 'auto' or 'manual', got {mode!r}")
    if mode == "manual" and not task.subtasks:
        raise RelayError(f"task {task.name!r} lists no subtasks, so it has no MANUAL mode")
    if chains is not None and mode == "manual":
        raise RelayError("--chains is Alg. 2 over Eq. 3's chains; MANUAL mode lists its own subtasks")
    if chains is not None and chains > len(task.alg2.roots):
        raise RelayError(f"task {task.name!r} lists {len(task.alg2.roots)} chain root(s) (Alg2.roots), "
                         f"--chains {chains} asks for more")
    max_nodes = max_nodes or (len(task.subtasks) if mode == "manual" else task.schedule.max_nodes)
    graph = load_graph(task, out, seed, mode=mode) if resume and (out / "graph.json").exists() else []
    if graph and chains is not None and json.loads((out / "graph.json").read_text()).get("merge", True) != merge:
        raise RelayError(f"{out} was trained {'without' if merge else 'with'} merging; resume it the same way")
    if resume:
        log(f"resuming from {len(graph)} finished node(s) in {out}")
    out.mkdir(parents=True, exist_ok=True)
    run = Training(task, out, seed, log, mode, curve, merge if chains is not None else None, graph)
    if mode == "manual":
        return learn_manual(run, max_nodes)
    if chains is not None:
        return learn_multi_relay_networks(run, chains, max_nodes)
    return alg1(run, max_nodes)


def alg1(run: Training, max_nodes: int) -> list[Node]:
    """Alg. 1 LearnRelayNetworks, from the nodes `run` already has (resume). With task.schedule.keep_best
    (our addition, `best_graph_size`) it hands out the graph whose line-10 check was best, and
    stops after task.schedule.graph_patience nodes in a row below it."""
    task, graph, log = run.task, run.graph, run.log
    if not graph:  # lines 2-8: PolicySearch from rho_0 under T_0, ComputeThreshold, add N_0 and its edge
        train_node(task, graph, task.mu_rho0, task.sigma_rho0, None, node_seed(run.seed, 0), log, on_update=run.watch())
        run.finished(0)
    while True:  # line 10
        k = len(graph) - 1
        rate = run.check(list(range(len(graph))), "graph")  # "while pi_k does not succeed from rho"
        checks = [n.check for n in graph]
        if task.schedule.keep_best and best_graph_size(checks) == len(graph):
            run.save(run.out / "best")  # the best graph so far, as it is now (the next node refits V_k)
        if rate >= task.schedule.success_target:
            break
        if len(graph) >= max_nodes:
            log(f"stopping at the maximum of {max_nodes} nodes without reaching {100 * task.schedule.success_target:.0f}% success")
            break
        if task.schedule.keep_best and task.schedule.graph_patience and stalled(checks, task.schedule.graph_patience):
            log(f"stopping: the last {task.schedule.graph_patience} node(s) each left the graph below its best check "
                f"({100 * checks[best_graph_size(checks) - 1]:.0f}% with {best_graph_size(checks)} node(s))")
            break
        mu = run.next_rho(k)  # line 12: rho_{k+1} = N(Eq. 3's answer, sigma_node^2)
        # lines 11, 13-17: T_{k+1}, PolicySearch on Eq. 4, ComputeThreshold, add N_{k+1} and its edge to N_k
        train_node_tries(task, graph, mu, task.sigma_node, k, node_seed(run.seed, len(graph)), log,
                         on_update_for=run.watch)
        run.finished(0)
    return handed_out_graph(run) if task.schedule.keep_best else graph


def handed_out_graph(run: Training) -> list[Node]:
    """The graph of the best line-10 check (best_graph_size), loaded from out/best if it is smaller."""
    size = best_graph_size([n.check for n in run.graph])
    if size == len(run.graph):
        return run.graph
    best = load_graph(run.task, run.out / "best", run.seed, mode=run.mode)
    if len(best) != size:
        raise RelayError(f"{run.out / 'best'} holds {len(best)} node(s), the checks in {run.out} say {size}")
    run.log(f"Alg. 1 hands out its best graph: the first {size} of {len(run.graph)} nodes (success from rho "
            f"{100 * run.graph[size - 1].check:.0f}% in its check, the whole graph {100 * run.graph[-1].check:.0f}%)")
    return best


def best_graph_size(checks: list) -> int:
    """Our addition to Alg. 1 (Schedule.keep_best): how many nodes of the chain to hand out, from
    the line-10 checks (checks[k]: success from rho of nodes 0..k; None: not recorded): the
    graph that succeeded most often, the smallest of equals. Alg. 1 only ever adds nodes, and
    a weak deep node makes the graph worse than before it (execution starts at the highest
    V, which is the deepest node's, since each level's V carries alpha times its parent's)."""
    return int(np.argmax([-1.0 if c is None else c for c in checks])) + 1


def stalled(checks: list, patience: int) -> bool:
    """Our addition (Schedule.graph_patience): the last `patience` nodes each left the graph
    strictly below the best check before them (ties, e.g. 0 % after 0 %, are not worse: a
    stepping-stone node may not succeed from rho yet)."""
    c = [-1.0 if x is None else x for x in checks]
    return len(c) > patience and all(x < max(c) for x in c[-patience:])


def learn_manual(run: Training, max_nodes: int) -> list[Node]:
    """MANUAL (paper, Experiments; its humanoid): Alg. 1's loop, with node k's rho_k, parent,
    env options and budget from task.subtasks[k] instead of Eq. 3."""
    task, graph, log = run.task, run.graph, run.log
    while True:
        if graph:
            if run.check(list(range(len(graph))), "graph") >= task.schedule.success_target:  # line 10
                break
            if len(graph) >= max_nodes:
                log(f"stopping at the last subtask without reaching {100 * task.schedule.success_target:.0f}% success")
                break
        k = len(graph)
        st = task.subtasks[k]
        log(f"MANUAL subtask {k}: mu_rho_{k} = {np.round(st.mu, 3).tolist()}, parent {st.parent}, "
            f"env options {st.env_kwargs}")
        train_node(task, graph, st.mu, st.sigma, st.parent, node_seed(run.seed, k), log, budget=st.steps,
                   env_kwargs=st.env_kwargs, on_update=run.watch())
        run.finished(0)
    return graph


# ---- Alg. 2 LearnMultiRelayNetworks (Appendix A): chains, merged when D_KL < epsilon ---
def learn_multi_relay_networks(run: Training, chains: int, max_nodes: int) -> list[Node]:
    """Alg. 2 LearnMultiRelayNetworks (Appendix A): `chains` chains, chain i grown by Alg. 1 from
    its own root task.alg2.roots[i]; when Eq. 3 proposes a rho_{k+1} within D_KL < epsilon of
    a node N~ of an earlier chain (and run.merge), a policy from rho_N~ that relays to N_k is
    trained instead: a second edge of N~, which ends chain i."""
    task, graph, log = run.task, run.graph, run.log
    for i, (mu0, sigma0) in enumerate(task.alg2.roots[:chains]):  # line 4
        chain = [j for j, n in enumerate(graph) if n.chain == i]
        if not chain:  # lines 5-10: the chain's root from its rho_0
            train_node(task, graph, mu0, sigma0, None, node_seed(run.seed, len(graph)), log,
                       label=f"chain {i} node {len(graph)}", on_update=run.watch())
            chain.append(run.finished(i))
        while graph[chain[-1]].edge_of is None:  # a merge ends the chain (line 20's break)
            k = chain[-1]
            if run.check(chain, f"chain {i}") >= task.schedule.success_target:  # line 12
                break
            if len(chain) >= max_nodes:
                log(f"stopping at the maximum of {max_nodes} nodes without reaching "
                    f"{100 * task.schedule.success_target:.0f}% success")
                break
            mu = run.next_rho(k)  # line 14
            near = nearest_node(task, graph, mu, task.sigma_node, i)  # line 16
            if near is not None:
                log(f"Alg. 2: nearest earlier-chain node {near[0]}, D_KL(rho_{near[0]} || rho_{len(graph)}) = "
                    f"{near[1]:.3f} (epsilon {task.alg2.merge_epsilon:g}" + ("" if run.merge else ", merging off") + ")")
            if run.merge and near is not None and near[1] < task.alg2.merge_epsilon:
                j = near[0]  # lines 17-20: train from N~'s rho, relaying to N_k: a second edge of N~
                train_node_tries(task, graph, graph[j].mu, graph[j].sigma, k, node_seed(run.seed, len(graph)), log,
                                 label=f"chain {i} merge edge {j}->{k}", on_update_for=run.watch)
                graph[-1].edge_of = j
                log(f"Alg. 2: chain {i} merged into node {j} (node {j} now hands over to {graph[j].parent} or {k})")
            else:  # lines 13, 15, 22-25: as Alg. 1's lines 11, 13-17
                train_node_tries(task, graph, mu, task.sigma_node, k, node_seed(run.seed, len(graph)), log,
                                 label=f"chain {i} node {len(graph)}", on_update_for=run.watch)
            chain.append(run.finished(i))
    return graph


def kl_gaussians(task: Task, mu0: np.ndarray, sigma0: np.ndarray, mu1: np.ndarray, sigma1: np.ndarray) -> float:
    """D_KL(N(mu0, diag sigma0^2) || N(mu1, diag sigma1^2)), the mean difference with the
    task's angles wrapped:
        1/2 sum_i [ (sigma0_i / sigma1_i)^2 + (mu0_i - mu1_i)^2 / sigma1_i^2 - 1 - ln (sigma0_i / sigma1_i)^2 ].
    With equal covariances it is half the squared Mahalanobis distance of the means, so
    task.alg2.merge_epsilon = 0.5 merges when the means are less than one standard deviation
    apart (measured along the line joining them): a policy trained from rho_N~ has then
    started from the bulk of rho_{k+1} already."""
    d = task.difference(np.asarray(mu0, float), np.asarray(mu1, float))
    s0, s1 = np.asarray(sigma0, float), np.asarray(sigma1, float)
    # entries with no spread in either are left out (the robots' x, which nothing depends on, and
    # y, which valid_state sets from the pose); with the formula they would give 0/0
    fixed = (s0 == 0) & (s1 == 0)
    if np.any((s0 == 0) != (s1 == 0)):
        return math.inf  # a point mass against a spread
    d, r = d[~fixed], (s0[~fixed] / s1[~fixed]) ** 2
    return 0.5 * float(np.sum(r + d ** 2 / s1[~fixed] ** 2 - 1.0 - np.log(r)))


def nearest_node(task: Task, graph: list[Node], mu: np.ndarray, sigma: np.ndarray, chain: int):
    """Alg. 2 line 16: among the nodes of the earlier chains (the set D; a merge edge is not a
    node), the one whose rho is closest to N(mu, sigma^2) in KL: (index, D_KL), or None."""
    nodes = [j for j, n in enumerate(graph) if n.chain < chain and n.edge_of is None]
    if not nodes:
        return None
    kl = [kl_gaussians(task, graph[j].mu, graph[j].sigma, mu, sigma) for j in nodes]
    return nodes[int(np.argmin(kl))], float(min(kl))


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
    """Each chain's strategy of an Alg. 2 graph (`chain_entries`) executed from rho, starting
    at the highest V among its entries: success, mean return, samples, task.alg2.direction's
    counts. For a merged chain this is "the second chain after the junction" (paper, Sec. 5)."""
    rows = []
    for i in sorted({g.chain for g in graph}):
        among = chain_entries(graph, i)
        ev = evaluate(task, graph, ev_seed, n, among=among)
        own = [j for j in among if graph[j].chain == i]
        merge = next((j for j in own if graph[j].edge_of is not None), None)
        rows.append({"chain": i, "entries": among, "samples": int(sum(graph[j].samples for j in own)),
                     "merged_into": None if merge is None else graph[merge].edge_of,
                     "success_rate": float(ev.success.mean()), "mean_return": float(ev.returns.mean()),
                     "started_at": {int(k): int(c) for k, c in zip(*np.unique([a[0] for a in ev.active],
                                                                                return_counts=True))},
                     "direction": None if task.alg2.direction is None else
                     {str(d): int(c) for d, c in zip(*np.unique([task.alg2.direction(o) for o in ev.obs], return_counts=True))}})
    return rows


# ---- Applying relay networks: batched rollouts, one env per episode, one torch call per node ---
@dataclass
class Rollouts:
    returns: np.ndarray  # (B,) undiscounted sum of env rewards
    discounted: np.ndarray  # (B,) J of the rollout: sum gamma^t r_t (+ alpha gamma^tf g, Eq. 4)
    failed: np.ndarray  # (B,) ended by a failure condition of T (or T_0 for the root)
    handed: np.ndarray  # (B,) ended by a hand-over to the parent (single-node rollouts)
    judge: Callable[[np.ndarray, bool], bool]  # task.success
    lengths: np.ndarray  # (B,)
    start_obs: np.ndarray  # (B, obs_dim)
    obs: list  # per episode (T+1, obs_dim) observations
    active: list  # per episode (T+1,) index of the node in control
    rewards: list  # per episode (T,) rewards, relay bonus included
    frames: list | None = None  # per episode [(step, rgb image)] when rendered
    starts: np.ndarray | None = None  # (B, d) the start states

    @functools.cached_property
    def success(self) -> np.ndarray:
        """(B,) task.success on each whole episode, judged when first asked for (a node's checks
        may judge by Schedule.check_success instead)."""
        return np.array([self.judge(o, bool(f)) for o, f in zip(self.obs, self.failed)], bool)


def _rollouts(task: Task, graph: list[Node], starts: np.ndarray, seed: int, env_kwargs: dict,
              first: Callable, rule: Callable, ends_fail: bool = False, frame_every: int = 0) -> Rollouts:
    """Roll out deterministic policies from `starts` (B, d) in task.make_env(**env_kwargs), one
    env per episode stepped in lockstep, one torch call per node. `first(obs)` gives the node in
    control at the start (B,); after every step `rule(obs, active)` gives (the node in control
    next, which episodes end here by the rule, the relay bonus they are paid). An end by the
    rule is a failure if `ends_fail` (the root's T_0), else a hand-over; a failure of T pays
    no bonus. frame_every > 0: also keep an rgb_array frame every that many steps."""
    B = len(starts)
    if frame_every:
        env_kwargs = {**env_kwargs, "render_mode": "rgb_array"}
    env_list = [task.make_env(**env_kwargs) for _ in range(B)]
    obs = np.stack([task.reset_to(e, s, seed + i) for i, (e, s) in enumerate(zip(env_list, starts))]).astype(np.float32)
    gen = torch.Generator().manual_seed(seed)
    gamma = task.ppo.gamma
    active = first(obs)
    alive = np.ones(B, bool)
    ret, disc, failed, handed = np.zeros(B), np.zeros(B), np.zeros(B, bool), np.zeros(B, bool)
    obs_hist, act_hist, rew_hist = [[o.copy()] for o in obs], [[a] for a in active], [[] for _ in range(B)]
    frames = [[(0, e.render())] for e in env_list] if frame_every else None
    t = 0
    while alive.any():
        stepped = alive.copy()
        actions = np.zeros((B, env_list[0].action_space.shape[0]), np.float32)
        for k in np.unique(active[stepped]):
            idx = np.flatnonzero(stepped & (active == k))
            actions[idx] = graph[k].agent.act(obs[idx], True, gen)
        env_end = np.zeros(B, bool)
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
            disc[i] += gamma ** t * bonus[i]  # Eq. 4: alpha gamma^t_f V_parent(s_tf)
            rew_hist[i][-1] += bonus[i]
        if ends_fail:
            failed |= ended  # T_0's extra condition is a failure ...
        else:
            handed |= ended  # ... a hand-over is not
        env_end |= ended
        for i in np.flatnonzero(stepped):
            obs_hist[i].append(obs[i].copy())
            act_hist[i].append(active[i])
            if frame_every and ((t + 1) % frame_every == 0 or env_end[i]):
                frames[i].append((t + 1, env_list[i].render()))
        alive = stepped & ~env_end
        t += 1
    for e in env_list:
        e.close()
    obs_arr = [np.array(h) for h in obs_hist]
    return Rollouts(ret, disc, failed, handed, task.success, np.array([len(r) for r in rew_hist]),
                    np.array([h[0] for h in obs_arr]), obs_arr, [np.array(a) for a in act_hist],
                    [np.array(r) for r in rew_hist], frames, np.asarray(starts))


def rollout_node(task: Task, graph: list[Node], k: int, starts: np.ndarray, seed: int) -> Rollouts:
    """Node k alone under its own T_k (Alg. 1 line 11), in its own physics, as PPO trains it:
    a hand-over into the parent's zone ends the rollout with the Eq. 4 bonus, the root's T_0
    ends it as a failure. What Alg. 3 and the value regressions roll out."""
    hook = relay_hook(task, graph, k)

    def rule(obs, active):
        return (active, *hook(obs))
    return _rollouts(task, graph, starts, seed, graph[k].env_kwargs, lambda obs: np.full(len(obs), k), rule,
                     ends_fail=_uses_t0(graph[k]))


def execute(task: Task, graph: list[Node], starts: np.ndarray, seed: int, start_node: int | None = None,
            env_kwargs: dict | None = None, among: list[int] | None = None, frame_every: int = 0) -> Rollouts:
    """Applying relay networks: run the graph from each start (deterministic policies) until
    T ends the episode. It begins at `start_node` or, if None, where `start_nodes` says (the
    highest V); after every step `_switch` applies task.switching (hand over to the parent
    whenever V_parent > V-bar_parent, repeatedly, in the same step). In the original task's
    env, or in task.make_env(**env_kwargs). `among`: the graph entries it may use (one chain
    of Alg. 2's graph, see `chain_entries`; default all); a merged node (Alg. 2) picks one of
    its edges among them by task.alg2.edge_choice. frame_every > 0: keep rgb frames (a video)."""
    rng = np.random.default_rng(seed)  # Alg. 2's random edge choice
    allowed = np.ones(len(graph), bool)
    if among is not None:
        allowed[:] = False
        allowed[list(among)] = True

    def first(obs):
        if start_node is None:
            active = _choose_edge(task, graph, start_nodes(task, graph, obs, allowed), obs, np.ones(len(obs), bool),
                                  rng, allowed)
        else:
            active = np.full(len(obs), start_node)
        return _switch(task, graph, active, obs, rng, allowed)

    def rule(obs, active):
        return _switch(task, graph, active, obs, rng, allowed), np.zeros(len(obs), bool), np.zeros(len(obs))
    return _rollouts(task, graph, starts, seed, env_kwargs or {}, first, rule, frame_every=frame_every)


def evaluate(task: Task, graph: list[Node], seed: int, n: int | None = None,
             among: list[int] | None = None) -> Rollouts:
    """The graph (or the chain `among`) from the ORIGINAL rho on `n` seeded starts (default
    task.schedule.eval_episodes)."""
    rng = np.random.default_rng(seed)
    starts = task.sample_states(task.mu_rho, task.sigma_rho, n or task.schedule.eval_episodes, rng)
    return execute(task, graph, starts, seed, among=among)


def start_nodes(task: Task, graph: list[Node], obs: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """Execution's first node for each observation (B, obs_dim), among the `allowed` entries.

    task.alg2.start_rule "value" (the paper, "Applying Relay Networks"): the node whose V(s) is
    highest. "zone" (our addition, for Alg. 2's graphs): of the nodes whose good zone holds
    s, the one fewest hand-overs from its root, the highest V among equals; the highest V
    where no zone holds s. Each level's V carries alpha times its parent's, so the values of
    chains of different depth are not comparable (on the hopper with two chains the deep,
    failing chain always had the highest V). Within one chain the two rules differ only where
    an ancestor's zone holds s but the zone in between does not.
    """
    if task.alg2.start_rule not in ("value", "zone"):
        raise RelayError(f"task.alg2.start_rule must be 'value' or 'zone', got {task.alg2.start_rule!r}")
    first = np.flatnonzero(allowed)
    if task.alg2.start_rule == "value":
        return first[np.argmax(np.stack([value(graph[k], obs) for k in first]), axis=0)]
    zone, v = (np.stack(z) for z in zip(*(in_zone(task, graph[k], obs) for k in first)))  # (K, B)
    rank = np.where(zone, np.array([depth(graph, k) for k in first])[:, None], len(graph))  # outside: last
    return first[np.argmax(np.where(rank == rank.min(0), v, -np.inf), axis=0)]


def edges_of(graph: list[Node]) -> dict[int, list[int]]:
    """Alg. 2's merged nodes: node j -> the graph entries that are its edges, [j, e, ...] (an
    entry e with e.edge_of == j starts from j's rho and relays to another chain)."""
    out = {}
    for e, n in enumerate(graph):
        if n.edge_of is not None:
            out.setdefault(n.edge_of, [n.edge_of]).append(e)
    return out


def _choose_edge(task: Task, graph: list[Node], active: np.ndarray, obs: np.ndarray, entered: np.ndarray,
                 rng: np.random.Generator, allowed: np.ndarray | None = None) -> np.ndarray:
    """Where control has just `entered` (B,) a merged node, pick which of its edges (which
    parent's strategy) to follow: the one whose V(s) is highest, or one at random (Alg. 2,
    task.alg2.edge_choice), among the `allowed` entries (K,) bool. Elsewhere `active` is unchanged."""
    if task.alg2.edge_choice not in ("value", "random"):
        raise RelayError(f"task.alg2.edge_choice must be 'value' or 'random', got {task.alg2.edge_choice!r}")
    active = active.copy()
    for j, entries in edges_of(graph).items():
        idx = np.flatnonzero(entered & np.isin(active, entries))
        entries = [e for e in entries if allowed is None or allowed[e]]
        if not len(idx) or not entries:
            continue
        if task.alg2.edge_choice == "value":
            active[idx] = np.asarray(entries)[np.argmax(np.stack([value(graph[e], obs[idx]) for e in entries]), 0)]
        else:
            active[idx] = rng.choice(entries, size=len(idx))
    return active


def _hand_over(task: Task, graph: list[Node], active: np.ndarray, obs: np.ndarray,
               rng: np.random.Generator | None = None, allowed: np.ndarray | None = None) -> np.ndarray:
    """Move control to the parent while the state is in the parent's zone, V_parent(s) >
    V-bar_parent (execution rule); a merged parent then picks its edge (Alg. 2)."""
    active = active.copy()
    for _ in range(len(graph)):
        parents = np.array([-1 if graph[k].parent is None else graph[k].parent for k in active])
        moved = np.zeros(len(active), bool)
        for p in np.unique(parents[parents >= 0]):
            idx = np.flatnonzero(parents == p)
            good = in_zone(task, graph[p], obs[idx])[0]
            active[idx[good]] = p
            moved[idx[good]] = True
        if not moved.any():
            break
        active = _choose_edge(task, graph, active, obs, moved, rng or np.random.default_rng(0), allowed)
    return active


def _switch(task: Task, graph: list[Node], active: np.ndarray, obs: np.ndarray,
            rng: np.random.Generator | None = None, allowed: np.ndarray | None = None) -> np.ndarray:
    """The execution rule of task.switching.

    "parent": hand over to the parent while V_parent(s) > V-bar_parent.
    "any" (the paper's non-parent switching, used for its humanoid): in addition, when the
    active node's own V(s) <= V-bar (its state left its good zone, which also happens to a
    root, which has no parent to hand over to), switch to the node whose V(s) is highest,
    then apply the parent rule again.
    "max" (the NR baseline's rule): the node whose V(s) is highest, at every step.
    """
    if task.switching not in ("parent", "any", "max"):
        raise RelayError(f"task.switching must be 'parent', 'any' or 'max', got {task.switching!r}")
    active = _hand_over(task, graph, active, obs, rng, allowed)
    if task.switching == "any" and len(graph) > 1:
        zone, v = zip(*(in_zone(task, n, obs) for n in graph))
        zone, v = np.stack(zone), np.stack(v)  # (K, B)
        left = ~zone[active, np.arange(len(obs))]
        active[left] = np.argmax(v[:, left], axis=0)
        active = _hand_over(task, graph, active, obs, rng, allowed)
    elif task.switching == "max":  # NR's execution: the policy of the highest V, every step
        active = np.argmax(np.stack([value(n, obs) for n in graph]), axis=0)
    return active


# ---- Checkpoints: graph.json (nodes, edges, thresholds) + node_k.pt (pi_k, V_k) --------
def save_graph(task: Task, graph: list[Node], out: Path, seed: int, name: str = "graph.json",
               mode: str = "auto", merge: bool | None = None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    nodes = []
    for k, n in enumerate(graph):
        n.agent.save(out / f"node_{k}.pt.tmp")
        os.replace(out / f"node_{k}.pt.tmp", out / f"node_{k}.pt")  # a kill mid-write leaves the earlier file
        nodes.append({"mu": n.mu.tolist(), "sigma": n.sigma.tolist(), "parent": n.parent, "v_bar": n.v_bar, "w": n.w,
                      "samples": n.samples, "seconds": n.seconds, "t0": n.t0, "file": f"node_{k}.pt",
                      "zone": None if n.zone is None else n.zone.tolist(), "env_kwargs": n.env_kwargs,
                      "confusion": n.confusion, "chain": n.chain, "edge_of": n.edge_of, "check": n.check,
                      "done": n.done, "node_check": n.node_check, "tries": n.tries,
                      "alg3": None if n.alg3 is None else {"starts": n.alg3["starts"].tolist(), "R_bar": n.alg3["R_bar"],
                                                           "start_obs": n.alg3["start_obs"].tolist(),
                                                           "good": n.alg3["good"].tolist()}})
    meta = {"task": task.name, "seed": seed, "mode": mode, "state_dim": len(task.mu_rho), "nodes": nodes}
    if merge is not None:  # Alg. 2: merged (Gamma) or not (Gamma')
        meta["merge"] = merge
    write_atomic(out / name, json.dumps(meta, indent=1))


def write_atomic(path: Path, text: str) -> None:
    """Write through a temporary file and a rename: a kill mid-write leaves the previous file intact."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def load_graph(task: Task, out: Path, seed: int | None = None, name: str = "graph.json",
               mode: str | None = None) -> list[Node]:
    """Load a saved graph; RelayError (one line) on a missing, corrupt or mismatched one."""
    path = Path(out) / name
    if not path.exists():
        raise RelayError(f"no saved graph in {out} ({name} missing)")
    try:
        meta = json.loads(path.read_text())
        nodes_meta = meta["nodes"]
    except (ValueError, KeyError, TypeError) as e:
        raise RelayError(f"{path}: corrupt graph file ({type(e).__name__})") from None
    if meta.get("task") != task.name:
        raise RelayError(f"{path} holds a graph for task {meta.get('task')!r}, not {task.name!r}")
    if seed is not None and meta.get("seed") != seed:
        raise RelayError(f"{path} was trained with --seed {meta.get('seed')}, not {seed}; resume with that seed")
    if mode is not None and meta.get("mode", "auto") != mode:
        raise RelayError(f"{path} holds a {meta.get('mode', 'auto')} graph, not {mode}; resume it in that mode")
    graph = []
    for m in nodes_meta:
        try:
            file = Path(out) / m["file"]
            node = Node(np.array(m["mu"], float), np.array(m["sigma"], float), m["parent"], None, float(m["v_bar"]),
                        m["w"], int(m["samples"]), float(m["seconds"]), bool(m.get("t0", False)),
                        None if m.get("zone") is None else np.array(m["zone"], float).reshape(-1, len(m["mu"])),
                        dict(m.get("env_kwargs") or {}), m.get("confusion"), int(m.get("chain", 0)),
                        None if m.get("edge_of") is None else int(m["edge_of"]),
                        None if m.get("check") is None else float(m["check"]),
                        m.get("done"), None if m.get("node_check") is None else float(m["node_check"]),
                        int(m.get("tries", 1)), _alg3_of(m.get("alg3")))
        except (KeyError, TypeError, ValueError) as e:
            raise RelayError(f"{path}: corrupt node entry ({type(e).__name__}: {e})") from None
        try:
            node.agent = Agent.load(file)
        except ValueError as e:
            raise RelayError(str(e)) from None
        graph.append(node)
    env = task.make_env()
    if graph and graph[0].agent.obs_dim != env.observation_space.shape[0]:
        raise RelayError(f"{path}: the saved policies observe {graph[0].agent.obs_dim} numbers, "
                         f"task {task.name!r} gives {env.observation_space.shape[0]}")
    return graph


def _alg3_of(m: dict | None) -> dict | None:
    if m is None:
        return None
    return {"starts": np.array(m["starts"], float), "start_obs": np.array(m["start_obs"], np.float32),
            "good": np.array(m["good"], bool), "R_bar": float(m["R_bar"])}


def handed_out(task: Task, out: Path) -> tuple[list[Node], list[Node]]:
    """(the graph Alg. 1 handed out, all nodes it trained) of a run folder: out/best when
    Alg. 1 kept a smaller graph than it trained (Schedule.keep_best), else the whole graph."""
    trained = load_graph(task, out)
    best = Path(out) / "best"
    if (best / "graph.json").exists() and len(trained) > best_graph_size([n.check for n in trained]):
        return load_graph(task, best), trained
    return trained, trained


# ---- CLI -------------------------------------------------------------------------------
def episode_measures(task: Task, ro: Rollouts) -> dict:
    """Means over the rollouts of the task's per-episode measures (Task.measures), as mean_NAME."""
    return {f"mean_{k}": float(np.mean([fn(o) for o in ro.obs])) for k, fn in task.measures.items()}


def summary(task: Task, graph: list[Node], ev: Rollouts, seed: int, wall: float | None,
            trained: list[Node] | None = None) -> dict:
    """The CLI's result table; with more than one node, node 0 alone from the same starts
    too (what the relay adds). `trained`: all nodes Alg. 1 trained, when it handed out fewer
    (Schedule.keep_best); samples count them all. `wall`: seconds of this command (None when it
    did not train everything itself: evaluate, resume; the nodes' own seconds are reported)."""
    alone = None
    if len(graph) > 1:
        ro = execute(task, graph[:1], ev.starts, seed)
        alone = {"success_rate": float(ro.success.mean()), "mean_return": float(ro.returns.mean()),
                 **episode_measures(task, ro)}
    trained = trained or graph
    return {"root_alone": alone, "task": task.name, "seed": seed, "nodes": len(graph), "trained_nodes": len(trained),
            "samples": int(sum(n.samples for n in trained)), "checks": [n.check for n in trained],
            "wall_seconds": None if wall is None else round(wall, 1),
            "node_seconds": round(sum(n.seconds for n in trained), 1), "success_rate": float(ev.success.mean()),
            "mean_return": float(ev.returns.mean()), "eval_episodes": len(ev.returns), **episode_measures(task, ev),
            "per_node": [{"node": k, "parent": n.parent, "mu_rho": np.round(n.mu, 4).tolist(), "v_bar": n.v_bar,
                          "samples": n.samples, "seconds": round(n.seconds, 1), "chain": n.chain,
                          "edge_of": n.edge_of} for k, n in enumerate(graph)]}


def print_summary(s: dict, log=print) -> None:
    chains = "chains" in s
    log(f"\n{'node':>4} {'parent':>6} " + (f"{'chain':>5} {'edge of':>7} " if chains else "")
        + f"{'mu_rho':<36} {'V-bar':>12} {'samples':>9} {'seconds':>8}")
    for n in s["per_node"]:
        mu = "[" + ", ".join(f"{v:.2f}" for v in n["mu_rho"]) + "]"
        log(f"{n['node']:>4} {str(n['parent']):>6} "
            + (f"{n.get('chain', 0):>5} {str(n.get('edge_of') if n.get('edge_of') is not None else ''):>7} "
               if chains else "")
            + f"{mu:<36} {n['v_bar']:>12.1f} {n['samples']:>9,d} {n['seconds']:>8.1f}")
    for c in s.get("chains", []):
        log(f"chain {c['chain']}: entries {c['entries']}, {c['samples']:,d} samples"
            + ("" if c["merged_into"] is None else f", merged into node {c['merged_into']}")
            + f"; from rho: success {100 * c['success_rate']:.0f}%, mean return {c['mean_return']:.1f}"
            + ("" if not c["direction"] else ", direction " + ", ".join(f"{k} {v}x" for k, v in c["direction"].items())))
    if s.get("trained_nodes", s["nodes"]) > s["nodes"]:
        log(f"Alg. 1's checks from rho, graphs of 1..{s['trained_nodes']} nodes: "
            + ", ".join("-" if c is None else f"{100 * c:.0f}%" for c in s["checks"])
            + f"; it handed out the best, the first {s['nodes']} nodes (the samples count all {s['trained_nodes']})")
    log(f"task {s['task']}, seed {s['seed']}: {plural(s['nodes'], 'node')}, {s['samples']:,d} samples, "
        + (f"{s['wall_seconds']:.0f} s; " if s.get("wall_seconds") is not None else
           f"{s['node_seconds']:.0f} s of node training; ")
        + f"success from rho {100 * s['success_rate']:.0f}% over {s['eval_episodes']} fresh rollouts, "
        f"mean return {s['mean_return']:.1f}" + _measures(s))
    checks = s.get("checks") or []
    if not chains and len(checks) >= s["nodes"] and checks[s["nodes"] - 1] is not None:
        log(f"(Alg. 1's line-10 check of the same graph: {100 * checks[s['nodes'] - 1]:.0f}% on other starts drawn "
            "from rho; Alg. 1 chose the graph by that check, so the fresh rollouts are the unbiased number)")
    a = s.get("root_alone")
    if a:
        log(f"node 0 alone from the same starts: success {100 * a['success_rate']:.0f}%, mean return "
            f"{a['mean_return']:.1f}" + _measures(a))


def _measures(s: dict) -> str:
    return "".join(f", mean {k[5:].replace('_', ' ')} {v:.2f}" for k, v in s.items() if k.startswith("mean_")
                   and k != "mean_return" and v is not None)


def _error(e: Exception) -> int:
    print(f"relay.py: error: {e}", file=sys.stderr)
    return 2


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit code 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def _count(name):
    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if v < 0 or (name != "--seed" and v == 0):
            raise argparse.ArgumentTypeError(f"{name} must be {'>= 0' if name == '--seed' else '>= 1'}, got {v}")
        return v
    return parse


def make_run_folder(out: Path) -> None:
    """Create the run folder `out`, or RelayError (one line) where it cannot be one."""
    if out.exists() and not out.is_dir():
        raise RelayError(f"--out {out} is a file, not a run folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RelayError(f"--out {out}: cannot create the run folder ({e.strerror})") from None


def saved_nodes(out: Path, argv: list[str]) -> str:
    """What an interrupted training run left in `out`, and the command that continues it."""
    try:
        n = len(json.loads((out / "graph.json").read_text())["nodes"])
    except (OSError, ValueError, KeyError, TypeError):
        n = 0
    if not n:
        return f"no node had finished, nothing is saved in {out}; run the same command to start again"
    again = [a for a in argv if a != "--resume"] + ([] if "--out" in argv else ["--out", str(out)]) + ["--resume"]
    return (f"{plural(n, 'finished node')} saved in {out}; continue with: python relay.py "
            + " ".join(shlex.quote(a) for a in again))


def plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


def parser() -> argparse.ArgumentParser:
    p = _Parser(prog="relay.py", description="Relay networks (Kumar, Ha, Liu, CoRL 2018): learn a graph of PPO "
                "policies that relay to each other, or evaluate a saved one.",
                epilog="The paper's baselines and figures: experiments/baselines.py; pictures and videos of a run "
                "folder: experiments/render.py; seed sweeps: experiments/seeds.py")
    p.add_argument("task", help=f"which task: {', '.join(sorted(TASKS))}, or FILE.py[:NAME], a Task of your own "
                   "(NAME, default `task`: a relay.Task or a function returning one)")
    p.add_argument("--out", type=Path, help="run folder (default runs/TASK)")
    p.add_argument("--seed", type=_count("--seed"), default=0, help="random seed (default 0)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run from its last finished node")
    p.add_argument("--evaluate", type=Path, metavar="DIR", help="re-evaluate the graph saved in DIR, no training")
    p.add_argument("--episodes", type=_count("--episodes"), help="evaluation rollouts (default 100)")
    p.add_argument("--max-nodes", type=_count("--max-nodes"), help="stop Alg. 1 after this many nodes")
    p.add_argument("--mode", choices=["auto", "manual"], help="auto: Alg. 1 with Eq. 3; manual: the task's listed "
                   "subtasks (default: the task's mode)")
    p.add_argument("--chains", type=_count("--chains"), help="Alg. 2: learn this many chains from the task's "
                   "chain roots, merging later chains into earlier ones")
    p.add_argument("--no-merge", action="store_true", help="with --chains: never merge (the paper's Gamma')")
    p.add_argument("--start-rule", choices=["value", "zone"], help="execution's first node: value (the paper: "
                   "highest V) or zone (ours: the shallowest node whose good zone holds the state); default: the task's")
    return p


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = parser()
    args = p.parse_args(argv)
    if args.no_merge and args.chains is None:
        p.error("--no-merge needs --chains N")
    torch.set_num_threads(1)  # small networks: 1 thread is as fast as 2 (benchmark/ppo_vs_sb3.py)
    try:
        task = get_task(args.task)
    except RelayError as e:
        return _error(e)
    if args.episodes:
        task.schedule.eval_episodes = args.episodes
    if args.start_rule:
        task.alg2.start_rule = args.start_rule
    out = args.out or Path("runs") / (task.name if args.chains is None else
                                      f"{task.name}-chains{args.chains}" + ("-nomerge" if args.no_merge else ""))
    try:
        if args.evaluate is not None:
            return evaluate_folder(task, args.evaluate, args.seed)
        return train_folder(task, out, args)
    except RelayError as e:
        return _error(e)
    except NonFiniteError as e:
        print(f"relay.py: stopped: {e}; {saved_nodes(out, argv)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"\nrelay.py: interrupted; {saved_nodes(out, argv)}", file=sys.stderr)
        return 130


def evaluate_folder(task: Task, folder: Path, seed: int) -> int:
    """--evaluate DIR: the saved graph Alg. 1 handed out, from the original rho, and its summary."""
    if not folder.is_dir():
        raise RelayError(f"run folder {folder} " + ("is a file, not a folder" if folder.exists() else "does not exist"))
    graph, trained = handed_out(task, folder)
    ev = evaluate(task, graph, seed + 7)
    s = summary(task, graph, ev, seed, None, trained)
    if any(n.chain for n in graph):
        s["chains"] = chain_summary(task, graph, seed + 7)
    print_summary(s)
    return 0


def train_folder(task: Task, out: Path, args) -> int:
    """Learn the graph into the run folder `out` (or resume it), then evaluate it and write summary.json."""
    t0 = time.perf_counter()
    if not args.resume and (out / "graph.json").exists():
        raise RelayError(f"{out} already holds a trained graph; pass --resume to continue it or --out to start anew")
    if args.resume and not out.is_dir():
        raise RelayError(f"--resume: there is no run folder {out}; drop --resume to start a new run there")
    make_run_folder(out)
    mode = args.mode or task.mode
    learn_relay_networks(task, out, args.seed, args.resume, args.max_nodes, mode=mode,
                         chains=args.chains, merge=not args.no_merge)
    graph, trained = handed_out(task, out)  # what --evaluate will load, too
    ev = evaluate(task, graph, args.seed + 7)
    s = summary(task, graph, ev, args.seed, None if args.resume else time.perf_counter() - t0, trained)
    s["method"] = mode.upper()
    if args.chains is not None:
        s["chains"], s["merge"] = chain_summary(task, graph, args.seed + 7), not args.no_merge
    write_atomic(out / "summary.json", json.dumps(s, indent=1))  # last: a readable one means the run ended
    print_summary(s)
    print(f"graph and summary saved in {out}/; pictures: python experiments/render.py {shlex.quote(args.task)} {out}")
    return 0



# ---- Tasks, as data: cartpole swing-up (Appendix B.1), planar robots (B.2-B.4), humanoid (B.5) ---
def cartpole_success(obs: np.ndarray, failed: bool) -> bool:
    """Still on the track at the time limit, pole within ~18 deg of upright for the last 1 s."""
    return (not failed) and len(obs) > 50 and bool(np.all(obs[-50:, 1] > 0.95))


def cartpole_side(obs: np.ndarray) -> str:
    """The side the pole is caught from: sin theta where it last came within 45 deg of upright
    (theta > 0 leans the pole towards -x, "left")."""
    up = obs[:, 1] > math.cos(math.pi / 4)
    entries = np.flatnonzero(up[1:] & ~up[:-1]) + 1
    if not len(entries):
        return "upright throughout" if up.all() else "never up"
    return "left" if obs[entries[-1], 2] > 0 else "right"


def cartpole_task() -> Task:
    pi = math.pi
    return Task(
        name="cartpole",
        make_env=lambda **kw: gym.make("RelayCartpoleSwingUp-v0", disable_env_checker=True, **kw),
        obs_of_state=envs.CartpoleSwingUp.observation_of_state,
        constraint=envs.CartpoleSwingUp.constraint,
        # state [x, theta, x_dot, theta_dot]; theta = 0 upright, pi hanging
        mu_rho=np.array([0.0, pi, 0.0, 0.0]), sigma_rho=np.array([0.05, 0.05, 0.05, 0.05]),
        # wide start distributions: a node's good zone lies inside the region it trained on,
        # so the width of rho_k sets how far each Eq. 3 step can reach
        mu_rho0=np.zeros(4), sigma_rho0=np.array([0.3, 0.8, 0.5, 1.5]),
        sigma_node=np.array([0.3, 0.8, 0.5, 1.5]),
        # |x| <= 0.5: otherwise Eq. 3 lowers V most cheaply by pushing the cart towards the track end
        state_low=np.array([-0.5, -4.0, -5.0, -10.0]), state_high=np.array([0.5, 4.0, 5.0, 10.0]),
        root_termination=lambda obs: obs[:, 1] < 0.0,  # pole below horizontal (Appendix B.1)
        success=cartpole_success, schedule=Schedule(root_steps=200_000, node_steps=300_000, node_success=0.85),
        # MANUAL mode (--mode manual, the paper's MANUAL baseline): a user's chain upright -> horizontal -> hanging
        subtasks=[Subtask(np.zeros(4), np.array([0.3, 0.8, 0.5, 1.5]), None),
                  Subtask(np.array([0.0, pi / 2, 0.0, 0.0]), np.array([0.3, 0.8, 0.5, 1.5]), 0),
                  Subtask(np.array([0.0, pi, 0.0, 0.0]), np.array([0.3, 0.8, 0.5, 1.5]), 1)],
        angles=(1,),
        # Alg. 2 (--chains 2): the first root leans right (theta < 0: towards +x), the second
        # left; one-sided (sigma_theta 0.2, sigma_theta_dot 0.5), so that each root's good zone
        # lies on its side (with 0.4 and 1.5 both chains' Eq. 3 steps went to theta < 0)
        alg2=Alg2(roots=[(np.array([0.0, -0.5, 0.0, 0.0]), np.array([0.3, 0.2, 0.5, 0.5])),
                         (np.array([0.0, 0.5, 0.0, 0.0]), np.array([0.3, 0.2, 0.5, 0.5]))], direction=cartpole_side),
    )


def robot_task(name: str, env_id: str, cls, start: str, **overrides) -> Task:
    """A PlanarRobot task: rho = the named start `start` with small noise, rho_0 = standing
    with wider noise (the root's simpler task), states [x, y, theta, q, x_dot, y_dot,
    theta_dot, q_dot] with x fixed at 0 (nothing depends on it), C(s) = the robot's
    constraint plus "resting on the ground"."""
    n = len(cls.links) - 1
    starts = cls.named_starts()
    q_lo, q_hi = np.array([l.limits for l in cls.links[1:]]).T

    def per_entry(y, theta, q, v, omega, q_dot):  # a vector over the state layout, x entry 0
        return np.array([0.0, y, theta, *[q] * n, v, v, omega, *[q_dot] * n])
    task = Task(
        name=name,
        make_env=lambda **kw: gym.make(env_id, disable_env_checker=True, **kw),
        obs_of_state=cls.observation_of_state,
        constraint=cls.resting_constraint, valid_state=cls.valid_state,
        mu_rho=starts[start], sigma_rho=per_entry(0.005, 0.005, 0.005, 0.005, 0.005, 0.005),
        mu_rho0=starts["standing"], sigma_rho0=per_entry(0.0, 0.1, 0.1, 0.2, 0.5, 0.5),
        sigma_node=per_entry(0.0, 0.2, 0.2, 0.3, 1.0, 1.0),
        state_low=np.array([0.0, 0.0, -math.pi, *q_lo, -3.0, -3.0, -10.0, *[-15.0] * n]),
        state_high=np.array([0.0, 2.0, math.pi, *q_hi, 3.0, 3.0, 10.0, *[15.0] * n]),
        root_termination=lambda obs: cls.root_failed(np.hstack([np.zeros((len(obs), 1)), obs])),
        success=cls.success_rule(), measures={"distance": cls.forward_distance, "time_up": cls.time_up},
        schedule=Schedule(root_steps=600_000, node_steps=1_500_000, min_steps=300_000, patience=6, node_success=0.8,
                          node_eval_every=25, node_eval_episodes=16, max_nodes=5, success_target=0.8),
    )
    lean = np.zeros(len(starts["standing"]))
    lean[2] = 0.15  # torso pitch (theta > 0 leans back)
    # Alg. 2 (--chains 2, the paper's hopper): the first root leans back, the second forward
    task.alg2.roots = [(starts["standing"] + lean, task.sigma_rho0), (starts["standing"] - lean, task.sigma_rho0)]
    return configured(task, **overrides)


def humanoid_task(assist: float = 2000.0) -> Task:
    """Humanoid walks (Appendix B.5) in MANUAL mode: node 0 learns to walk with the torso
    pitch assist on (envs.PlanarHumanoid's 2-D stand-in for the paper's sagittal-plane
    restriction); node 1 learns without it, from standing with its pitch and joints
    disturbed, to bring the robot back to states node 0's V calls good. At run time the
    physics is unconstrained and the executor may switch to any node (non-parent switching)."""
    cls = envs.PlanarHumanoid
    task = robot_task("humanoid", "RelayPlanarHumanoid-v0", cls, "standing", switching="any", mode="manual",
                      root_steps=1_500_000, node_steps=1_500_000, success_target=0.9)
    n = len(cls.links) - 1
    disturbed = np.array([0.0, 0.0, 0.3, *[0.2] * n, 0.5, 0.5, 1.0, *[1.0] * n])
    task.subtasks = [Subtask(task.mu_rho0, task.sigma_rho0, None, {"torso_assist": assist}),
                     Subtask(task.mu_rho0, disturbed, 0, {})]
    return task


TASKS: dict[str, Callable[[], Task]] = {
    "cartpole": cartpole_task,
    "hopper": lambda: robot_task("hopper", "RelayHopper-v0", envs.Hopper, "supine"),
    "walker-push": lambda: robot_task("walker-push", "RelayWalker2D-v0", envs.Walker2D, "pushed", success_target=0.9),
    # gamma 0.998: V looks ~4 s ahead, not ~1 s, and a walker can fall seconds after a hand-over;
    # check_success: a node's check from rho_k allows a fall before it gets up and walks (see
    # PlanarRobot.recovered_rule), else the checks keep "stay balanced" policies that cannot get up;
    # node_tries 3: whether node 1's PPO finds the hand-over at all varies from seed to seed;
    # settle 0.2 s: a get-up's swing through the root's bounds for under 0.2 s is not yet up
    "walker": lambda: robot_task("walker", "RelayWalker2D-v0", envs.Walker2D, "supine", success_target=0.7,
                                 ppo=PPOConfig(gamma=0.998), check_success=envs.Walker2D.recovered_rule(),
                                 node_tries=3, success=envs.Walker2D.success_rule(settle=0.2)),
    "humanoid": humanoid_task,
}


def get_task(spec: str) -> Task:
    """A built-in task by name, or a user's own from FILE.py[:NAME]: NAME (default `task`) is
    a Task, or a function of no arguments that returns one. RelayError (one line) otherwise."""
    if spec in TASKS:
        return TASKS[spec]()
    file, _, name = spec.partition(":")
    if not file.endswith(".py"):
        raise RelayError(f"unknown task {spec!r}: choose from {', '.join(sorted(TASKS))}, or give FILE.py[:NAME]")
    if not Path(file).is_file():
        raise RelayError(f"task file {file} does not exist")
    import importlib.util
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


if __name__ == "__main__":
    sys.modules.setdefault("relay", sys.modules[__name__])  # a user's task file imports this module, not a copy
    sys.exit(main())
