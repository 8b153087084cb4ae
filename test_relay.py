"""The paper as executable claims (Kumar, Ha, Liu, CoRL 2018), with real pymunk and real torch.

Tiny budgets, seeded, no wall-clock asserts. Run: pytest
"""
import csv
import dataclasses
import json
import math
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import envs
import relay
sys.path.insert(0, str(Path(__file__).parent / "experiments"))
import baselines  # noqa: E402  (the paper's experiments, beside the method)
import chains  # noqa: E402
import failures  # noqa: E402
import render  # noqa: E402
from ppo import PPO, Agent, NonFiniteError, PPOConfig, clip_grad_norm, fit_value, gae

torch.set_num_threads(1)
HERE = Path(__file__).parent


# ------------------------------------------------------------------ helpers
def value_agent(obs_dim, act_dim, feature: int, scale: float = 100.0) -> Agent:
    """A real Agent whose V is strictly increasing in observation[feature] and whose policy
    outputs 0: weights set by hand so tests know where V crosses a threshold."""
    torch.manual_seed(0)
    a = Agent(obs_dim, act_dim, hidden=(4, 4))
    with torch.no_grad():
        for layer in list(a.v) + list(a.pi):
            if isinstance(layer, torch.nn.Linear):
                layer.weight.zero_()
                layer.bias.zero_()
        a.v[0].weight[0, feature] = 0.5  # tanh(0.5 f) then tanh(. ) then * scale: monotone in f
        a.v[2].weight[0, 0] = 1.0
        a.v[4].weight[0, 0] = scale
        a.obs_rms.var[:] = 10.0 ** 2  # as if trained on every state (the trust region has its own tests) ...
        a.obs_rms.var[feature] = 1.0  # ... while V stays tanh(0.5 f) of the raw feature
    return a


def short_cartpole(limit: int):
    """The cartpole env with a time limit of `limit` steps (the task's is 400, 8 s): the same
    physics, shorter episodes, so that tests that train run in seconds."""
    return lambda **kw: gym.make("RelayCartpoleSwingUp-v0", disable_env_checker=True, max_episode_steps=limit, **kw)


def small_task(limit: int = 100, **changes) -> relay.Task:
    tiny = dict(ppo=PPOConfig(n_envs=2, n_steps=64, epochs=2, minibatch=64, hidden=(16, 16)), root_steps=256,
                node_steps=256, node_eval_every=2, node_eval_episodes=2, eval_episodes=4, threshold_samples=8,
                regression_episodes=2, max_nodes=2,
                make_env=short_cartpole(limit))
    return relay.configured(relay.cartpole_task(), **{**tiny, **changes})


def in_process(main, args, capsys) -> tuple[int, str]:
    """(exit code, stderr) of a CLI's main(args) run in this process (argparse errors exit)."""
    try:
        code = main(list(args))
    except SystemExit as e:
        code = e.code
    return code, capsys.readouterr().err


def run_cli(*args, cwd=HERE):
    return subprocess.run([sys.executable, str(HERE / "relay.py"), *args], capture_output=True, text=True, cwd=cwd,
                          timeout=300)


# ------------------------------------------------------------------ environment (Appendix B.1)
def test_cartpole_passes_gymnasium_check_env():
    check_env(envs.CartpoleSwingUp(), skip_render_check=True)
    check_env(gym.make("RelayCartpoleSwingUp-v0").unwrapped, skip_render_check=True)


def test_state_set_then_get_round_trips():
    env = envs.CartpoleSwingUp()
    for s in ([0.3, 0.7, -1.2, 2.5], [-1.5, -3.0, 0.4, -7.0], [0.0, math.pi - 1e-9, 0.0, 0.0]):
        env.reset(options={"state": s})
        np.testing.assert_allclose(env.state, s, atol=1e-12)


def test_observation_of_state_is_the_env_observation_in_numpy_and_torch():
    env = envs.CartpoleSwingUp()
    obs, _ = env.reset(seed=3)
    for _ in range(20):
        obs, *_ = env.step(env.action_space.sample())
        np.testing.assert_allclose(env.observation_of_state(env.state), obs, atol=1e-6)
    s = torch.tensor(env.state, requires_grad=True)
    o = env.observation_of_state(s, torch)
    o[1].backward()  # d cos(theta) / d theta = -sin(theta)
    assert s.grad[1].item() == pytest.approx(-math.sin(env.state[1]), abs=1e-9)


def test_upright_is_unambiguous_and_hanging_wraps_to_one_observation():
    obs = envs.CartpoleSwingUp.observation_of_state(np.array([[0, math.pi, 0, 0], [0, -math.pi, 0, 0]]))
    np.testing.assert_allclose(obs[0], obs[1], atol=1e-12)
    assert envs.wrap_angle(2 * math.pi + 0.1) == pytest.approx(0.1)


def test_reward_is_cos_theta_minus_x2_minus_control_plus_2():
    env = envs.CartpoleSwingUp()
    env.reset(options={"state": [0.5, 0.0, 0.0, 0.0]})
    _, r, *_ = env.step(np.array([0.5], np.float32))
    x, th = env.state[0], env.state[1]
    assert r == pytest.approx(math.cos(th) - x * x - 0.01 * 0.25 + 2, abs=1e-9)


def test_leaving_the_track_terminates_and_time_limit_truncates():
    env = gym.make("RelayCartpoleSwingUp-v0")
    env.reset(options={"state": [1.99, 0.0, 3.0, 0.0]})
    _, _, term, trunc, _ = env.step(np.array([1.0], np.float32))
    assert term and not trunc
    env.reset(seed=0)
    for t in range(400):
        _, _, term, trunc, _ = env.step(np.zeros(1, np.float32))
        assert not term
    assert trunc


def test_unpushed_pole_falls_from_near_upright():
    env = envs.CartpoleSwingUp()
    env.reset(options={"state": [0.0, 0.05, 0.0, 0.0]})
    angles = []
    for _ in range(100):
        env.step(np.zeros(1, np.float32))
        angles.append(abs(env.state[1]))
    assert max(angles) > 3.0  # swung down through hanging: gravity acts, physics not frozen


def test_bad_state_option_is_rejected():
    with pytest.raises(ValueError, match="4 finite numbers"):
        envs.CartpoleSwingUp().reset(options={"state": [0.0, float("nan"), 0.0, 0.0]})


def test_rgb_array_render():
    pytest.importorskip("pygame")
    env = gym.make("RelayCartpoleSwingUp-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (300, 600, 3) and frame.dtype == np.uint8 and frame.min() < 255
    env.close()


def test_same_seed_same_rollouts():
    task = relay.cartpole_task()
    graph = [relay.Node(task.mu_rho0, task.sigma_rho0, None, Agent(5, 1, (8, 8)))]
    a = relay.evaluate(task, graph, seed=5, n=3)
    b = relay.evaluate(task, graph, seed=5, n=3)
    for x, y in zip(a.obs, b.obs):
        np.testing.assert_array_equal(x, y)
    c = relay.evaluate(task, graph, seed=6, n=3)
    assert not np.array_equal(a.obs[0], c.obs[0])


# ------------------------------------------------------------------ Alg. 3 ComputeThreshold
def brute_force_split(v, good):
    cands = np.concatenate([[v.min() - 1], (np.sort(v)[1:] + np.sort(v)[:-1]) / 2, [v.max()]])
    acc = np.array([np.mean((v > c) == good) for c in cands])
    return acc.max(), cands


@pytest.mark.parametrize("seed", range(20))
def test_threshold_equals_brute_force_best_split(seed):
    rng = np.random.default_rng(seed)
    v = np.round(rng.normal(size=30), 1)  # rounding makes ties in V
    good = rng.random(30) < 1 / (1 + np.exp(-3 * v))
    v_bar = relay.best_split(v, good)
    best, _ = brute_force_split(v, good)
    assert np.mean((v > v_bar) == good) == pytest.approx(best)


def test_threshold_separates_good_from_bad_states():
    v = np.array([5.0, 1.0, 3.0, 9.0, 7.0, 2.0])
    good = v > 4
    v_bar = relay.best_split(v, good)
    assert 3.0 < v_bar < 5.0
    assert np.array_equal(v > v_bar, good)


def test_threshold_ties_go_to_the_conservative_split():
    # [1 bad, 2 good, 3 bad, 4 good]: splits at 1.5 and 3.5 both get 3/4 right
    assert relay.best_split(np.array([1.0, 2.0, 3.0, 4.0]), np.array([0, 1, 0, 1], bool)) == 3.5


def test_compute_threshold_falls_back_to_the_mean_of_all_returns_when_every_rollout_failed():
    task = small_task(limit=400, threshold_samples=12)
    agent = value_agent(5, 1, feature=1)  # V increases with cos(theta)
    graph = [relay.Node(task.mu_rho0, task.sigma_rho0, None, agent)]
    info = relay.compute_threshold(task, graph, 0, seed=1)
    relay.set_threshold(task, graph[0], info)
    v, v_bar = relay.value(graph[0], info["start_obs"]), graph[0].v_bar
    assert len(v) == 12
    ro = relay.rollout_node(task, graph, 0, info["starts"], 1)
    assert ro.failed.all()  # the do-nothing policy lets every pole fall below horizontal (T_0)
    R_bar = ro.discounted.mean()  # our fallback when no rollout survives; else the mean over survivors
    assert info["R_bar"] == pytest.approx(R_bar)
    np.testing.assert_array_equal(info["good"], ro.discounted > R_bar)
    best, _ = brute_force_split(v, info["good"])
    assert np.mean((v > v_bar) == info["good"]) == pytest.approx(best)


def test_alg3_draws_starts_from_1_5_sigma_and_r_bar_is_the_mean_return_of_the_unfailed_rollouts():
    # a child (no T_0) doing nothing under a hanging pole: a start with |x_dot| > 0.25 m/s rolls
    # the cart off the 2 m half-track within the 8 s (a failure), a slower one does not
    task = small_task(limit=400, threshold_samples=16)
    parent = relay.Node(task.mu_rho0, task.sigma_rho0, None, value_agent(5, 1, feature=1), v_bar=math.inf)
    child = relay.Node(np.array([0.0, math.pi, 0.0, 0.0]), np.array([0.0, 0.0, 0.3, 0.0]), 0,
                       value_agent(5, 1, feature=3))
    graph = [parent, child]
    th = relay.compute_threshold(task, graph, 1, seed=0)
    drawn = task.sample_states(child.mu, math.sqrt(1.5) * child.sigma, 16, np.random.default_rng(0))
    np.testing.assert_array_equal(th["starts"], drawn)  # line 3: M starts from N(mu_k, 1.5 Sigma_k)
    ro = relay.rollout_node(task, graph, 1, th["starts"], 0)
    assert 0 < ro.failed.sum() < len(ro.failed)  # both kinds of rollout
    assert th["R_bar"] == pytest.approx(ro.discounted[~ro.failed].mean())  # line 6: the unfailed ones only
    assert th["R_bar"] != pytest.approx(ro.discounted.mean())
    np.testing.assert_array_equal(th["good"], ro.discounted > th["R_bar"])  # lines 7-13


# ------------------------------------------------------------------ Eq. 3 next rho by SLSQP
def test_eq3_slsqp_satisfies_constraints_and_lowers_the_objective():
    # analytic V: high near the origin; good zone V >= 6 is the ball |s| <= 2; mu_rho far away
    V = lambda s: 10.0 - (s ** 2).sum()
    C = lambda s, xp: (1.0 - s[..., 1:2])  # environment constraint s_1 <= 1
    mu_rho = np.array([5.0, 5.0])
    x0 = np.array([0.1, 0.0])
    mu, info = relay.next_mu_rho(V, 6.0, x0, mu_rho, w=0.5, constraint=C)
    assert float(V(torch.tensor(mu))) >= 6.0 - 1e-6
    assert C(mu, np) >= -1e-6
    f = lambda s: float(V(torch.tensor(s))) + 0.5 * np.sum((s - mu_rho) ** 2)
    assert f(mu) < f(x0)
    # the analytic answer: on the good zone's boundary |s| = 2, pressed against s_1 = 1
    np.testing.assert_allclose(mu, [math.sqrt(3), 1.0], atol=1e-4)


def test_eq3_multistart_keeps_the_best_feasible_answer():
    # two good zones: around 0 (V >= 6 within radius 2) and around (4, 0) (radius 1); mu_rho = (6, 0)
    V = lambda s: torch.maximum(10.0 - (s ** 2).sum(), 7.0 - ((s - torch.tensor([4.0, 0.0], dtype=s.dtype)) ** 2).sum())
    mu_rho = np.array([6.0, 0.0])
    local, _ = relay.next_mu_rho(V, 6.0, np.array([0.1, 0.1]), mu_rho, w=1.0)
    both, info = relay.next_mu_rho(V, 6.0, np.array([[0.1, 0.1], [4.0, 0.5]]), mu_rho, w=1.0)
    assert np.linalg.norm(local) == pytest.approx(2.0, abs=1e-3)  # a local answer: the near zone's edge
    np.testing.assert_allclose(both, [5.0, 0.0], atol=1e-3)  # the far zone's edge is closer to mu_rho
    assert info["starts"] == 2 and info["success"]


def test_eq3_differentiates_through_a_real_value_network():
    task = relay.cartpole_task()
    node = relay.Node(task.mu_rho0, task.sigma_rho0, None, value_agent(5, 1, feature=1))
    V = relay.value_of_state(task, node)
    v_bar = float(V(torch.tensor([0.0, 0.5, 0.0, 0.0], dtype=torch.float64)).detach())
    mu, info = relay.next_mu_rho(V, v_bar, np.zeros(4), task.mu_rho, w=1.0, constraint=task.constraint,
                                 bounds=list(zip(task.state_low, task.state_high)))
    assert abs(mu[1]) == pytest.approx(0.5, abs=1e-3)  # V depends only on cos(theta): |theta| = 0.5 boundary
    assert info["objective_end"] < info["objective_start"]



def test_the_trust_region_leaves_states_far_from_the_nodes_data_out_of_its_zone(monkeypatch):
    task = relay.cartpole_task()
    node = relay.Node(task.mu_rho0, task.sigma_rho0, None, value_agent(5, 1, feature=1), v_bar=-1e9)  # V > V-bar anywhere
    node.agent.obs_rms.mean[:], node.agent.obs_rms.var[:] = 0.0, 1.0  # it saw each entry as N(0, 1)
    obs = task.obs_of_state(np.array([[0, 0.1, 0, 3.9], [0, 0.1, 0, 4.1]])).astype(np.float32)  # theta_dot 3.9, 4.1 std
    assert relay.TRUST_Z == 4.0 and relay.in_zone(task, node, obs)[0].tolist() == [True, False]
    monkeypatch.setattr(relay, "TRUST_Z", 5.0)
    assert relay.in_zone(task, node, obs)[0].tolist() == [True, True]
    assert not any(f.name == "trust_z" for f in dataclasses.fields(relay.Task))  # one rule for every task

def test_eq3_stays_inside_the_zones_trust_region(monkeypatch):
    # V rises with the cart position x only, so from an upright root's data it also rates the
    # hanging mu_rho as good: the plain Eq. 3 answer hangs (theta = pi), |z| = 20 in cos(theta)
    # from what the node trained on, outside the zone of in_zone. solve_eq3 re-solves with the
    # trust test and stops where cos(theta) = 1 - TRUST_Z * std = 0.6.
    task = relay.cartpole_task()
    node = relay.Node(task.mu_rho0, task.sigma_rho0, None, value_agent(5, 1, feature=0), w=1.0)
    node.agent.obs_rms.mean[1], node.agent.obs_rms.var[1] = 1.0, 0.1 ** 2  # the root saw cos(theta) = 1 +- 0.1
    V = relay.value_of_state(task, node)
    node.v_bar = float(V(torch.tensor([-0.3, math.pi, 0.0, 0.0], dtype=torch.float64)).detach())
    plain, _ = relay.next_mu_rho(V, node.v_bar, node.mu, task.mu_rho, node.w, task.constraint,
                                 list(zip(task.state_low, task.state_high)), task.difference)
    assert math.cos(plain[1]) == pytest.approx(-1.0, abs=1e-3) and plain[0] == pytest.approx(-0.3, abs=1e-3)
    assert relay.TRUST_Z == 4.0  # every task's
    mu, info = relay.solve_eq3(task, node)
    assert info["trust_resolved"] and info["success"]
    assert math.cos(mu[1]) == pytest.approx(0.6, abs=1e-3) and mu[0] == pytest.approx(-0.3, abs=1e-3)
    assert float(relay.trust_constraint(task, node)(torch.as_tensor(mu)).min()) >= -1e-6
    assert float(V(torch.as_tensor(mu)).detach()) >= node.v_bar - 1e-6
    monkeypatch.setattr(relay, "TRUST_Z", 25.0)  # the plain answer passes the test: kept as it is, to the bit
    same, info = relay.solve_eq3(task, node)
    assert not info["trust_resolved"] and same.tobytes() == plain.tobytes()


def test_appendix_d_w_balances_the_two_terms():
    v_good, mu_k, mu_rho = np.array([100.0, 300.0]), np.zeros(2), np.array([3.0, 4.0])
    w = relay.appendix_d_w(v_good, mu_k, mu_rho)
    assert w * 25.0 == pytest.approx(200.0)


# ------------------------------------------------------------------ Eq. 4 relay objective
def two_node_graph(task, v_bar):
    parent = relay.Node(task.mu_rho0, task.sigma_rho0, None, value_agent(5, 1, feature=1), v_bar=v_bar)
    torch.manual_seed(1)
    child = relay.Node(task.mu_rho, task.sigma_node, 0, Agent(5, 1, (8, 8), init_log_std=0.0))
    return [parent, child]


def test_relay_bonus_is_paid_only_on_handover():
    task = relay.cartpole_task()
    graph = two_node_graph(task, v_bar=0.0)
    obs = task.obs_of_state(np.array([[0, 0.1, 0, 0], [0, 3.0, 0, 0], [0, 1.4, 0, 0], [0, 1.7, 0, 0]])).astype(np.float32)
    v_parent = relay.value(graph[0], obs)
    graph[0].v_bar = float(np.sort(v_parent)[1]) + 1e-3  # between 2nd and 3rd
    handed, bonus = relay.relay_hook(task, graph, 1)(obs)
    np.testing.assert_array_equal(handed, v_parent > graph[0].v_bar)
    assert handed.sum() == 2
    np.testing.assert_allclose(bonus[handed], task.alpha * v_parent[handed], rtol=1e-6)
    assert np.all(bonus[~handed] == 0)


def test_root_hook_ends_on_t0_with_no_bonus():
    task = relay.cartpole_task()
    graph = two_node_graph(task, 0.0)
    obs = task.obs_of_state(np.array([[0, 0.1, 0, 0], [0, 2.0, 0, 0]])).astype(np.float32)
    end, bonus = relay.relay_hook(task, graph, 0)(obs)
    assert end.tolist() == [False, True] and np.all(bonus == 0)
    end, _ = relay.relay_hook(relay.configured(task, root_termination=None), graph, 0)(obs)  # ONE: no T_0
    assert not end.any()



def test_eq4_the_rollouts_return_adds_the_bonus_alpha_v_parent_discounted_at_the_handover_step():
    # J(tau) = sum_t gamma^t r_t + alpha gamma^t_f V_parent(s_tf) for a hand-over at t_f; a
    # rollout that fails while in the parent's zone ends as a failure, with no bonus
    task = relay.cartpole_task()
    graph = two_node_graph(task, 0.0)
    graph[0].v_bar = float(relay.value(graph[0], task.obs_of_state(np.array([[0, 1.0, 0, 0]])).astype(np.float32))[0])
    starts = np.array([[0, 1.5, 0, -6.0],  # swings into the zone |theta| < 1 after a few steps
                       [1.99, 0.5, 5.0, 0.0]])  # in the zone, and off the track in its first step
    ro = relay.rollout_node(task, graph, 1, starts, 0)
    gamma, rew = task.ppo.gamma, ro.rewards[0]
    assert ro.handed[0] and not ro.failed[0] and len(rew) > 3
    t_f = len(rew) - 1
    env_r = np.append(rew[:-1], ro.returns[0] - rew[:-1].sum())  # the env's own rewards (returns has no bonus)
    v_tf = float(relay.value(graph[0], ro.obs[0][-1:])[0])
    assert v_tf > graph[0].v_bar
    expected = np.sum(gamma ** np.arange(len(env_r)) * env_r) + gamma ** t_f * task.alpha * v_tf
    assert ro.discounted[0] == pytest.approx(expected, rel=1e-9)
    assert rew[-1] == pytest.approx(env_r[-1] + task.alpha * v_tf, rel=1e-6)  # PPO sees it on the hand-over step
    assert ro.failed[1] and not ro.handed[1] and len(ro.rewards[1]) == 1
    assert ro.discounted[1] == pytest.approx(ro.returns[1])  # no bonus for a failure


def test_regression_targets_bootstrap_a_time_limit_cut_with_v_but_not_a_failure_or_a_handover():
    task = relay.cartpole_task()
    node = relay.Node(task.mu_rho0, task.sigma_rho0, None, value_agent(5, 1, feature=1))
    obs = [task.obs_of_state(np.array([[0, th, 0, 0] for th in (0.3, 0.2, 0.1)])).astype(np.float32)] * 3
    rewards = [np.array([1.0, 2.0])] * 3
    ro = relay.Rollouts(np.zeros(3), np.zeros(3), np.array([False, True, False]), np.array([False, False, True]),
                        task.success, obs, [np.zeros(3, int)] * 3, rewards, np.zeros((3, 4)))
    X, Y = relay.regression_targets(task, node, ro)
    gamma, v_end = task.ppo.gamma, float(relay.value(node, obs[0][-1:])[0])
    assert v_end > 1.0  # a bootstrap that is missing shows
    np.testing.assert_allclose(X, np.concatenate([o[:-1] for o in obs]))
    np.testing.assert_allclose(Y[:2], [1 + gamma * (2 + gamma * v_end), 2 + gamma * v_end], rtol=1e-6)  # cut: + V
    np.testing.assert_allclose(Y[2:], [1 + gamma * 2, 2, 1 + gamma * 2, 2], rtol=1e-6)  # failed, handed: no V


def test_a_root_rollout_ended_by_t0_is_a_failure_not_a_handover():
    task = relay.cartpole_task()
    graph = two_node_graph(task, 0.0)  # node 0: the root, trained under T_0 (the pole below horizontal)
    ro = relay.rollout_node(task, graph, 0, np.array([[0, 1.4, 0, 6.0]]), 0)  # falling past horizontal
    assert ro.failed[0] and not ro.handed[0] and len(ro.rewards[0]) < 50 and ro.obs[0][-1, 1] < 0  # T_0 ended it
    one = relay.configured(task, root_termination=None)  # the ONE baseline: no T_0, so the same start runs on
    assert len(relay.rollout_node(one, graph, 0, np.array([[0, 1.4, 0, 6.0]]), 0).rewards[0]) > len(ro.rewards[0])

def test_ppo_pays_the_hook_bonus_only_when_the_hook_ends_the_episode():
    task = relay.cartpole_task()
    graph = two_node_graph(task, 0.0)
    graph[0].v_bar = float(relay.value(graph[0], task.obs_of_state(np.array([[0, 1.2, 0, 0]])).astype(np.float32))[0])
    fns = [lambda: relay.StartFrom(task.make_env(), task, np.array([0, 1.6, 0, -3.0]), np.full(4, 0.05))] * 2
    ppo = PPO(fns, PPOConfig(n_envs=2, n_steps=64, norm_reward=False), agent=graph[1].agent,
              step_hook=relay.relay_hook(task, graph, 1), seed=0)
    z, act, logp, rew, done, val, nval = ppo.rollout()[0]
    big = rew > 100  # the bonus alpha * V_parent is ~ 30 * 100
    assert big.any(), "the pole swinging towards upright must cross V-bar"
    assert np.all(done[big]) and np.all(rew[~done.astype(bool)] < 4)


# ------------------------------------------------------------------ execution
def test_handover_happens_when_parent_value_exceeds_threshold():
    task = relay.cartpole_task()
    graph = two_node_graph(task, 0.0)
    graph[0].v_bar = float(relay.value(graph[0], task.obs_of_state(np.array([[0, 1.0, 0, 0]])).astype(np.float32))[0])
    starts = np.array([[0, 1.5, 0, -6.0], [0, -1.5, 0, 6.0]])  # swinging up through |theta| = 1
    ro = relay.execute(task, graph, starts, seed=0, start_node=1)
    for obs, active in zip(ro.obs, ro.active):
        v = relay.value(graph[0], obs)
        first = int(np.argmax(v > graph[0].v_bar))
        assert v[first] > graph[0].v_bar and np.all(v[:first] <= graph[0].v_bar)
        assert np.all(active[:first] == 1) and active[first] == 0
        assert np.all(active[first:] == 0)  # the root runs to the end


def test_execution_starts_at_the_node_with_highest_value():
    task = relay.cartpole_task()
    graph = two_node_graph(task, v_bar=1e9)  # never hand over
    graph[1].agent = value_agent(5, 1, feature=1, scale=-100.0)  # child's V is high where parent's is low
    ro = relay.execute(task, graph, np.array([[0, 0.1, 0, 0], [0, 3.0, 0, 0]]), seed=0)
    assert ro.active[0][0] == 0 and ro.active[1][0] == 1


# ------------------------------------------------------------------ PPO
def test_gae_matches_a_plain_reference_loop():
    rng = np.random.default_rng(0)
    T, N, g, lam = 7, 3, 0.9, 0.8
    r, v, nv = rng.normal(size=(T, N)), rng.normal(size=(T, N)), rng.normal(size=(T, N))
    d = (rng.random((T, N)) < 0.3).astype(float)
    adv, ret = gae(r, v, nv, d, g, lam)
    for n in range(N):
        for t in range(T):
            a, coef = 0.0, 1.0
            for u in range(t, T):
                delta = r[u, n] + g * nv[u, n] * (1 - d[u, n]) - v[u, n]
                a += coef * delta
                if d[u, n]:
                    break
                coef *= g * lam
            assert adv[t, n] == pytest.approx(a)
    np.testing.assert_allclose(ret, adv + v)


class Bandit(gym.Env):
    """Obs: a target in [-1, 1]; reward -(a - target)^2; fixed-length episodes cut by a time limit."""
    observation_space = gym.spaces.Box(-1, 1, (1,), np.float32)
    action_space = gym.spaces.Box(-2, 2, (1,), np.float32)

    def __init__(self, nan_at=None):
        self.nan_at, self.t, self.stepped_obs = nan_at, 0, []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.target = self.np_random.uniform(-1, 1, 1).astype(np.float32)
        return self.target, {}

    def step(self, a):
        self.t += 1
        r = -float((a[0] - self.target[0]) ** 2)
        self.target = self.np_random.uniform(-1, 1, 1).astype(np.float32)
        obs = self.target if self.nan_at is None or self.t < self.nan_at else np.array([np.nan], np.float32)
        self.stepped_obs.append(obs)
        return obs, r, False, False, {}


def test_truncation_is_bootstrapped_with_v_and_termination_is_not():
    fns = [lambda: gym.wrappers.TimeLimit(Bandit(), 5)] * 2
    ppo = PPO(fns, PPOConfig(n_envs=2, n_steps=12, norm_reward=False, norm_obs=False), seed=0)
    z, act, logp, rew, done, val, nval = ppo.rollout()[0]  # norm_obs=False: z is the raw target
    assert done.sum() == 4  # steps 5 and 10 of each env are time-limit cuts
    raw = -(np.clip(act[..., 0], -2, 2) - z[..., 0]) ** 2
    final = np.stack([e.unwrapped.stepped_obs for e in ppo.envs], 1)  # (T, N, 1): obs each step returned
    with torch.no_grad():
        v_final = ppo.agent.v(torch.as_tensor(final)).squeeze(-1).numpy()  # V(s_T) before the reset
    np.testing.assert_allclose(rew, raw + 0.99 * v_final * done, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(nval[:-1][done[:-1] == 0], val[1:][done[:-1] == 0])  # V(s_t+1) where it went on
    # GAE treats the cut as the end: nothing beyond it leaks into the advantage
    adv, _ = gae(rew, val, nval, done, 0.99, 0.95)
    t, n = np.argwhere(done == 1)[0]
    assert adv[t, n] == pytest.approx(rew[t, n] - val[t, n], abs=1e-5)
    # a termination (here: the hook ending every episode) pays no bootstrap
    ppo = PPO(fns, PPOConfig(n_envs=2, n_steps=4, norm_reward=False, norm_obs=False), seed=0,
              step_hook=lambda obs: (np.ones(len(obs), bool), np.zeros(len(obs))))
    z, act, logp, rew, done, val, nval = ppo.rollout()[0]
    np.testing.assert_allclose(rew, -(np.clip(act[..., 0], -2, 2) - z[..., 0]) ** 2, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])  # a property of PPO, not of one seed
def test_ppo_learns_a_trivially_learnable_task(seed):
    fns = [lambda: gym.wrappers.TimeLimit(Bandit(), 16)] * 4
    cfg = PPOConfig(n_envs=4, n_steps=64, epochs=4, minibatch=64, lr=3e-3, hidden=(16, 16), anneal_lr=False)
    torch.manual_seed(seed)
    ppo = PPO(fns, cfg, seed=seed)
    returns = []
    ppo.learn(256 * 30, lambda info: returns.append(info["mean_return"]) and False)
    assert np.mean(returns[-3:]) > 0.3 * np.mean(returns[:3])  # the squared error drops by >70%
    obs = np.linspace(-1, 1, 9, dtype=np.float32)[:, None]
    assert np.abs(ppo.agent.act(obs)[:, 0] - obs[:, 0]).mean() < 0.25


def test_clip_grad_norm_gives_torch_clip_grad_norm_bit_for_bit():
    """ppo.clip_grad_norm (the speed-up) computes what torch.nn.utils.clip_grad_norm_ does,
    to the bit, for gradients above and below the bound (a run trains the same numbers)."""
    torch.manual_seed(0)
    params = list(Agent(11, 3).parameters())
    for scale in (1e-3, 0.1, 10.0):
        grads = [scale * torch.randn_like(p) for p in params]
        for p, g in zip(params, grads):
            p.grad = g.clone()
        torch.nn.utils.clip_grad_norm_(params, 0.5)
        expected = [p.grad.clone() for p in params]
        for p, g in zip(params, grads):
            p.grad = g.clone()
        clip_grad_norm(params, 0.5)
        assert all(torch.equal(p.grad, e) for p, e in zip(params, expected))
    assert torch.linalg.vector_norm(torch.cat([p.grad.flatten() for p in params])) == pytest.approx(0.5, rel=1e-4)


def test_nonfinite_observation_stops_training_with_a_clear_error():
    ppo = PPO([lambda: Bandit(nan_at=3)], PPOConfig(n_envs=1, n_steps=8), seed=0)
    with pytest.raises(NonFiniteError, match="non-finite observation"):
        ppo.learn(8)


def test_save_load_gives_identical_actions_and_values(tmp_path):
    torch.manual_seed(0)
    a = Agent(5, 1, (8, 8))
    a.obs_rms.update(np.random.default_rng(0).normal(size=(50, 5)))
    a.ret_std.fill_(3.0)
    a.save(tmp_path / "a.pt")
    b = Agent.load(tmp_path / "a.pt")
    obs = np.random.default_rng(1).normal(size=(10, 5)).astype(np.float32)
    np.testing.assert_array_equal(a.act(obs), b.act(obs))
    np.testing.assert_array_equal(a.value(obs).detach().numpy(), b.value(obs).detach().numpy())


def test_value_regression_fits_the_targets():
    torch.manual_seed(0)
    a = Agent(1, 1, (16, 16))
    a.ret_std.fill_(50.0)  # as PPO's reward scaling leaves it
    obs = np.linspace(-1, 1, 256, dtype=np.float32)[:, None]
    before, after = fit_value(a, obs, 50 * obs[:, 0] + 100, epochs=200, lr=3e-3)
    assert after < 0.05 * before


# ------------------------------------------------------------------ Alg. 1, checkpoints, CLI
def test_alg1_builds_a_chain_checkpoints_it_and_resumes(tmp_path):
    task = small_task()
    graph = relay.learn_relay_networks(task, tmp_path, seed=0, log=lambda *_: None)
    # line 10: Alg. 1 stops early only when the graph succeeds from rho, else at max_nodes
    assert len(graph) == 2 or graph[0].check >= task.schedule.success_target
    assert [n.parent for n in graph] == [None, 0][:len(graph)]
    loaded = relay.load_graph(task, tmp_path, seed=0)
    obs = task.obs_of_state(task.sample_states(task.mu_rho, task.sigma_rho, 5, np.random.default_rng(0)))
    for n, m in zip(graph, loaded):
        np.testing.assert_array_equal(n.agent.act(obs.astype(np.float32)), m.agent.act(obs.astype(np.float32)))
        assert n.v_bar == m.v_bar
    # resume: an interrupted run continues from the finished nodes without retraining them
    meta = json.loads((tmp_path / "graph.json").read_text())
    meta["nodes"] = meta["nodes"][:1]
    (tmp_path / "graph.json").write_text(json.dumps(meta))
    task.schedule.success_target = 2.0  # never satisfied: keep adding nodes up to max_nodes
    resumed = relay.learn_relay_networks(task, tmp_path, seed=0, resume=True, log=lambda *_: None)
    assert len(resumed) == 2
    np.testing.assert_array_equal(resumed[0].agent.act(obs.astype(np.float32)),
                                  graph[0].agent.act(obs.astype(np.float32)))



def test_alg1_line12_gives_each_next_node_eq3s_answer_and_line17_its_edge_to_the_node_before(tmp_path):
    task = small_task(success_target=2.0, max_nodes=3)  # never done: three nodes
    lines = []
    graph = relay.learn_relay_networks(task, tmp_path, seed=0, log=lines.append)
    assert [n.parent for n in graph] == [None, 0, 1]  # a chain: node k+1 relays to node k
    answers = [json.loads(re.search(r"mu_rho_\d+ = (\[[^\]]*\])", l).group(1)) for l in lines if l.startswith("Eq. 3 ")]
    assert len(answers) == 2
    for k in (1, 2):
        np.testing.assert_allclose(graph[k].mu, answers[k - 1], atol=5e-4)  # rho_k's mean is Eq. 3's answer
        np.testing.assert_array_equal(graph[k].sigma, task.sigma_node)

def test_alg1_hands_out_its_best_checked_graph_as_it_was_at_that_check(tmp_path):
    # a success rule switched by the training log, so that on any machine the 2-node graph's line-10 check is the
    # best (100 %), the 1- and 3-node ones 0 %; node 2 (done after two checks of its own) refits V_1 in between
    on = {"now": False}
    def log(line):
        on["now"] = {"[node 1] done": True, "[node 2] done": False}.get(line[:13], on["now"])
    task = small_task(success_target=2.0, max_nodes=3, node_steps=512, success=lambda obs, failed: on["now"])
    graph = relay.learn_relay_networks(task, tmp_path, seed=0, log=log)
    trained, best = relay.load_graph(task, tmp_path / "trained"), relay.load_graph(task, tmp_path / "best")
    assert [n.check for n in trained] == [0.0, 1.0, 0.0] and trained[2].done
    assert len(graph) == 2 and graph[1].check == 1.0
    obs = task.obs_of_state(task.sample_states(task.mu_rho, task.sigma_node, 50, np.random.default_rng(0)))
    v_handed, v_trained = relay.value(graph[1], obs), relay.value(trained[1], obs)
    assert not np.allclose(v_handed, v_trained)  # node 2's hand-over regression changed V_1 after the check ...
    np.testing.assert_array_equal(v_handed, relay.value(best[1], obs))  # ... and node 1 is handed out as checked
    assert graph[1].v_bar == best[1].v_bar != trained[1].v_bar
    # the run folder holds what was handed out (a resume or --evaluate loads it); the summary counts every node
    assert len(relay.load_graph(task, tmp_path)) == 2 and not (tmp_path / "node_2.pt").exists()
    s = relay.summary(task, graph, relay.evaluate(task, graph, 7), 0, None, tmp_path)
    assert (s["nodes"], s["trained_nodes"], s["checks"]) == (2, 3, [0.0, 1.0, 0.0])
    assert s["samples"] == sum(n.samples for n in trained) > sum(n.samples for n in graph)
    # a resume goes on from every trained node (out/trained): nothing to train, the same graph handed out
    lines = []
    resumed = relay.learn_relay_networks(task, tmp_path, seed=0, resume=True, log=lines.append)
    assert len(resumed) == 2 and not any(line.startswith("[node") for line in lines)
    np.testing.assert_array_equal(relay.value(resumed[1], obs), v_handed)
    assert len(relay.load_graph(task, tmp_path / "trained")) == 3
    # the baselines count every node AUTO trained, and start an interrupted AUTO run afresh, folders too
    assert len(baselines.all_trained(task, tmp_path, graph)) == 3
    assert baselines.all_trained(task, tmp_path / "best", graph) is graph  # no trained/: the graph is all
    baselines._start_afresh(tmp_path)
    assert not any(tmp_path.iterdir())


def test_alg1_hands_out_the_graph_it_built_when_its_last_check_is_the_best(tmp_path):
    task = small_task(success_target=2.0, max_nodes=2, success=lambda obs, failed: True)  # every check 100 %
    graph = relay.learn_relay_networks(task, tmp_path, seed=0, log=lambda *_: None)
    assert len(graph) == 2 and not (tmp_path / "trained").exists()  # a tie goes to the graph Alg. 1 built


def test_resume_is_the_same_as_an_uninterrupted_run(tmp_path):
    task = small_task(success_target=2.0)
    full = relay.learn_relay_networks(task, tmp_path / "a", seed=3, log=lambda *_: None)
    relay.learn_relay_networks(task, tmp_path / "b", seed=3, max_nodes=1, log=lambda *_: None)
    resumed = relay.learn_relay_networks(task, tmp_path / "b", seed=3, resume=True, log=lambda *_: None)
    assert [n.v_bar for n in full] == [n.v_bar for n in resumed]
    np.testing.assert_allclose(full[1].mu, resumed[1].mu)


def test_corrupt_or_mismatched_checkpoint_is_a_one_line_error(tmp_path):
    task = small_task()
    relay.save_graph(task, [relay.Node(task.mu_rho0, task.sigma_rho0, None, Agent(5, 1, (8, 8)), 1.0)],
                     tmp_path, seed=0)
    with pytest.raises(relay.RelayError, match="--seed 0"):
        relay.load_graph(task, tmp_path, seed=1)
    (tmp_path / "node_0.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(relay.RelayError, match="not a readable agent checkpoint"):
        relay.load_graph(task, tmp_path)
    (tmp_path / "graph.json").write_text("{broken")
    with pytest.raises(relay.RelayError, match="corrupt"):
        relay.load_graph(task, tmp_path)


@pytest.mark.parametrize("args, message", [
    (["nonsense"], "unknown task"),
    (["cartpole", "--seed", "-1"], "--seed must be >= 0"),
    (["cartpole", "--seed", "x"], "--seed must be an integer"),
    (["cartpole", "--episodes", "0"], "--episodes must be >= 1"),
    (["cartpole", "--evaluate", "/nonexistent/run"], "does not exist"),
])
def test_cli_rejects_bad_input_with_exit_code_2(args, message, capsys):
    code, err = in_process(relay.main, args, capsys)
    assert code == 2
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_the_command_line_itself_exits_2_with_one_line_on_bad_input():
    p = run_cli("nonsense")  # the real `python relay.py`, as a user types it
    assert p.returncode == 2 and "unknown task" in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_cli_evaluate_reports_a_corrupt_run_folder_in_one_line(tmp_path):
    (tmp_path / "graph.json").write_text("[1, 2")
    p = run_cli("cartpole", "--evaluate", str(tmp_path))
    assert p.returncode == 2 and "corrupt" in p.stderr and "Traceback" not in p.stderr


def test_cli_evaluate_reproduces_its_numbers(tmp_path):
    task = relay.cartpole_task()
    torch.manual_seed(0)
    relay.save_graph(task, [relay.Node(task.mu_rho0, task.sigma_rho0, None, Agent(5, 1, (8, 8)), 1.0)],
                     tmp_path, seed=0)
    a = run_cli("cartpole", "--evaluate", str(tmp_path), "--episodes", "3")
    b = run_cli("cartpole", "--evaluate", str(tmp_path), "--episodes", "3")
    assert a.returncode == 0 and "success from rho" in a.stdout and a.stdout == b.stdout


# ------------------------------------------------------------------ a user's own gymnasium env
PENDULUM = HERE / "experiments" / "pendulum_task.py"


def pendulum_task(**changes) -> relay.Task:
    """The README's example (experiments/pendulum_task.py, a Task for gymnasium's Pendulum-v1,
    an env this project did not write), with a tiny budget."""
    tiny = dict(ppo=PPOConfig(n_envs=2, n_steps=64, epochs=2, hidden=(16, 16)), root_steps=256, node_steps=256,
                node_eval_every=2, node_eval_episodes=2, eval_episodes=4, threshold_samples=8,
                regression_episodes=2, max_nodes=2)
    return relay.configured(relay.get_task(str(PENDULUM)), **{**tiny, **changes})


def test_the_readmes_own_task_example_is_the_file_the_tests_train():
    text = (HERE / "README.md").read_text()
    assert "```python\n" + PENDULUM.read_text() + "```" in text


def test_every_task_field_with_a_default_is_set_by_some_task():
    # a Task field no task sets is one rule for every task: a constant, not data (alpha: the paper's 30
    # in every experiment, a number the alpha sweep of experiments/baselines.py sets)
    tasks = [make() for make in relay.TASKS.values()] + [relay.get_task(str(PENDULUM))]
    for f in dataclasses.fields(relay.Task):
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING or f.name == "alpha":
            continue
        default = f.default if f.default_factory is dataclasses.MISSING else f.default_factory()
        assert any(getattr(t, f.name) is not default and getattr(t, f.name) != default for t in tasks), f.name


def test_a_task_whose_returns_are_below_zero_is_refused_before_its_child_trains(tmp_path):
    raw = pendulum_task(make_env=lambda **kw: gym.make("Pendulum-v1", **kw), success_target=2.0)  # r in [-16.3, 0]
    with pytest.raises(relay.RelayError, match="needs returns above 0.*shift the task's rewards up"):
        relay.learn_relay_networks(raw, tmp_path, seed=0, log=lambda *_: None)
    assert len(relay.load_graph(raw, tmp_path)) == 1  # the root is kept; no child trained on a penalty


def test_a_parent_saved_without_alg3s_labels_is_refused_in_one_line():
    task = small_task()
    parent = relay.Node(task.mu_rho0, task.sigma_rho0, None, value_agent(5, 1, feature=1), v_bar=1.0)  # alg3=None
    with pytest.raises(relay.RelayError, match="saved without Alg. 3's labelled starts cannot be a parent"):
        relay.train_node(task, [parent], task.mu_rho, task.sigma_node, 0, seed=0, log=lambda *_: None)


def test_a_task_for_a_gymnasium_env_we_did_not_write(tmp_path):
    task = pendulum_task(success_target=2.0)  # never reached: both nodes train, both handed out
    graph = relay.learn_relay_networks(task, tmp_path, seed=0, log=lambda *_: None)
    assert [n.parent for n in graph] == [None, 0] and graph[0].v_bar > 0  # the shifted rewards pass Eq. 4's check
    loaded = relay.load_graph(task, tmp_path)
    assert [n.v_bar for n in loaded] == [n.v_bar for n in graph]
    ev = relay.evaluate(task, loaded, seed=0, n=2)
    assert [len(r) for r in ev.rewards] == [200, 200]  # Pendulum-v1's own time limit
    assert all(0.0 <= r.min() and r.max() <= 1.0 for r in ev.rewards)  # the task's reward, shifted to [0, 1]
    np.testing.assert_allclose(np.hypot(ev.obs[0][:, 0], ev.obs[0][:, 1]), 1.0, atol=1e-5)  # [cos, sin, theta_dot]


def test_failure_report_puts_each_failed_episode_under_the_node_in_control_at_its_end():
    # success judged on the start alone (cart starts at x > 0), so about half the episodes fail
    task = small_task(limit=30, sigma_rho=np.array([0.3, 0.05, 0.05, 0.05]),
                      success=lambda obs, failed: bool(obs[0, 0] > 0))
    graph = two_node_graph(task, v_bar=50.0)
    r = failures.failure_report(task, graph, seed=3, n=16)
    ro = relay.evaluate(task, graph, 3, 16)  # the same starts, independently
    ended = [int(a[-1]) for a, ok in zip(ro.active, ro.success) if not ok]
    assert 0 < len(ended) < 16 and r["failed_under"] == np.bincount(ended, minlength=2).tolist()
    for k, row in enumerate(r["nodes"]):
        for name, want in (("failed", False), ("succeeded", True)):
            got = [i for i in range(16) if ro.success[i] == want and (ro.active[i] == k).any()]
            assert row[name]["episodes"] == len(got)
            if got:  # V_k at the first step node k was in control
                v = [relay.value(graph[k], ro.obs[i][np.argmax(ro.active[i] == k)][None])[0] for i in got]
                np.testing.assert_allclose(row[name]["v_quartiles"][1], np.median(v), rtol=1e-3)


def test_failures_cli_runs_the_graph_with_a_threshold_set_by_v_bar_and_rejects_a_bad_one(tmp_path, capsys):
    task = relay.cartpole_task()
    relay.save_graph(task, two_node_graph(task, v_bar=50.0), tmp_path, seed=0)
    assert failures.main(["cartpole", str(tmp_path), "--episodes", "2", "--v-bar", "0=123.5"]) == 0
    assert "node 0 (V-bar 123.5)" in capsys.readouterr().out and not (tmp_path / "failures.json").exists()
    assert failures.main(["cartpole", str(tmp_path), "--episodes", "2"]) == 0
    assert "node 0 (V-bar 50.0)" in capsys.readouterr().out and (tmp_path / "failures.json").exists()
    assert failures.main(["cartpole", str(tmp_path), "--v-bar", "2=1"]) == 2
    err = capsys.readouterr().err
    assert "--v-bar wants K=V with K a node of the graph (0-1) and V a finite number, got '2=1'" in err and len(err.splitlines()) == 1
    for bad in ("0=abc", "0=nan", "0=inf"):
        assert failures.main(["cartpole", str(tmp_path), "--v-bar", bad]) == 2
        assert f"got '{bad}'" in capsys.readouterr().err


def test_failures_own_rho_starts_node_k_from_its_rho_k_and_wants_start_node(tmp_path, capsys):
    task = relay.cartpole_task()
    graph = two_node_graph(task, v_bar=0.0)  # V_0 increases in cos(theta): node 0's zone is the upper half
    graph[1].mu, graph[1].sigma = np.zeros(4), np.full(4, 0.01)  # rho_1 upright, inside node 0's zone; rho hangs
    relay.save_graph(task, graph, tmp_path, seed=0)
    for flags, first in (["--own-rho"], "node 0 3x"), ([], "node 1 3x"):  # handed to node 0 at once, or not
        assert failures.main(["cartpole", str(tmp_path), "--episodes", "3", "--start-node", "1", *flags]) == 0
        out = capsys.readouterr().out
        assert out.startswith("success from rho_1 " if flags else "success from rho ")
        assert f"in control after the first hand-overs: {first};" in out, out
    assert not (tmp_path / "failures.json").exists()
    assert failures.main(["cartpole", str(tmp_path), "--own-rho"]) == 2
    assert "give --start-node K" in capsys.readouterr().err


def test_failures_replay_restarts_a_node_where_it_took_control_and_judges_the_episode_joined_and_cut():
    # every episode starts under the child and hands over to the root at step 5; success needs the
    # episode's own start (sin theta 0.56; the hand-over state's is 0.43) and exactly the 30-step limit,
    # so a replay judged alone or not cut at the limit is a failure
    task = small_task(limit=30, mu_rho=np.array([0.0, 0.6, 0.0, -2.0]), sigma_rho=np.full(4, 1e-3),
                      success=lambda obs, failed: not failed and len(obs) == 31 and obs[0, 2] > 0.55)
    graph = two_node_graph(task, v_bar=0.0)
    with torch.no_grad():
        graph[1].agent.v[-1].bias.fill_(1e6)  # the child's V above the root's: the child starts (highest V)
    graph[0].v_bar = float(relay.value(graph[0], task.obs_of_state(np.array([[0, 0.45, 0, 0]])).astype(np.float32))[0])
    ro = relay.evaluate(task, graph, 3, 6)
    assert [int(np.argmax(a == 0)) for a in ro.active] == [5] * 6 and ro.success.all()
    r = failures.failure_report(task, graph, seed=3, n=6, replay=0, copies=3)["replay"]
    assert r["groups"] == {"succeeded": {"episodes": 6, "plain_replay_repeats": 1.0, "copies_success": 1.0,
                                         "states_both_ways": 0}}
    never = failures.failure_report(task, graph, seed=3, n=6, replay=1, copies=3)["replay"]["groups"]["succeeded"]
    assert never["episodes"] == 6 and never["copies_success"] == 1.0  # the child from step 0: the episodes again


def test_failures_sampled_draws_actions_from_each_policys_gaussian_and_writes_no_report(tmp_path, capsys):
    agent, obs = Agent(5, 1, (8, 8), init_log_std=0.0), np.zeros((4, 5), np.float32)
    drawn = failures.Sampled(agent).act(obs, True, torch.Generator().manual_seed(0))
    np.testing.assert_array_equal(drawn, agent.act(obs, False, torch.Generator().manual_seed(0)))
    assert not np.allclose(drawn, agent.act(obs, True))
    task = relay.cartpole_task()
    relay.save_graph(task, two_node_graph(task, v_bar=50.0), tmp_path, seed=0)
    assert failures.main(["cartpole", str(tmp_path), "--episodes", "2", "--sampled"]) == 0
    assert "outcomes: " in capsys.readouterr().out and not (tmp_path / "failures.json").exists()
    assert failures.main(["cartpole", str(tmp_path), "--episodes", "2", "--replay", "0", "--copies", "1"]) == 0
    assert "replay: node 0 took control in none of these episodes" in capsys.readouterr().out
    assert failures.main(["cartpole", str(tmp_path), "--episodes", "2", "--replay", "1", "--copies", "1"]) == 0
    assert "replayed from where node 1 took control, judged episodes (2)" in capsys.readouterr().out
    assert "replay" in json.loads((tmp_path / "failures.json").read_text())
    assert failures.main(["cartpole", str(tmp_path), "--replay", "2"]) == 2
    assert capsys.readouterr().err.strip() == "failures.py: error: --replay wants a node of the graph (0-1), got 2"


def test_failures_start_node_starts_every_rollout_there_and_rejects_a_node_not_in_the_graph(tmp_path, capsys):
    task = small_task(limit=30)
    graph = two_node_graph(task, v_bar=1e9)  # no state is in node 0's zone: node 1 keeps control
    for k in (0, 1):
        r = failures.failure_report(task, graph, seed=3, n=4, start_node=k)
        assert r["first_in_control"] == [4 * (k == 0), 4 * (k == 1)] and r["start_node"] == k
    assert failures.failure_report(task, graph, seed=3, n=4)["first_in_control"] == \
        np.bincount([int(a[0]) for a in relay.evaluate(task, graph, 3, 4).active], minlength=2).tolist()
    relay.save_graph(relay.cartpole_task(), two_node_graph(relay.cartpole_task(), v_bar=50.0), tmp_path, seed=0)
    assert failures.main(["cartpole", str(tmp_path), "--episodes", "2", "--start-node", "1"]) == 0
    assert "after the first hand-overs: " in capsys.readouterr().out and not (tmp_path / "failures.json").exists()
    assert failures.main(["cartpole", str(tmp_path), "--start-node", "2"]) == 2
    assert capsys.readouterr().err.strip() == "failures.py: error: --start-node wants a node of the graph (0-1), got 2"


def test_rollout_plot_is_written(tmp_path):
    pytest.importorskip("matplotlib")
    task = relay.cartpole_task()
    graph = two_node_graph(task, 0.0)
    graph[0].v_bar = float(relay.value(graph[0], task.obs_of_state(np.array([[0, 1.0, 0, 0]])).astype(np.float32))[0])
    ro = relay.execute(task, graph, np.array([[0, 1.5, 0, -6.0]]), seed=0, start_node=1)
    assert render.plot_rollouts(ro, tmp_path / "r.png", obs_names=render.obs_names(task))
    assert (tmp_path / "r.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_rollouts_record_the_start_observation_and_every_step():
    task = relay.cartpole_task()
    graph = two_node_graph(task, v_bar=1e9)
    starts = np.array([[0.1, 0.2, 0.0, 0.0], [-0.3, 2.5, 0.5, 1.0]])
    for single in (False, True):
        ro = relay.rollout_node(task, graph, 1, starts, 0) if single else relay.execute(task, graph, starts, 0, 1)
        np.testing.assert_allclose(ro.start_obs, task.obs_of_state(starts), atol=1e-6)  # Alg. 3 needs V(s_i) of the start
        for i, (o, r, a) in enumerate(zip(ro.obs, ro.rewards, ro.active)):
            assert len(o) == len(r) + 1 == len(a) == len(ro.rewards[i]) + 1
            np.testing.assert_array_equal(o[0], ro.start_obs[i])
            assert ro.returns[i] == pytest.approx(np.sum(r))  # V-bar 1e9: no hand-over, no bonus
            assert not np.allclose(o[0], o[-1])


# ------------------------------------------------------------------ planar robots (Appendix B.2-B.4)
ROBOTS = [("RelayHopper-v0", envs.Hopper), ("RelayWalker2D-v0", envs.Walker2D),
          ("RelayPlanarHumanoid-v0", envs.PlanarHumanoid)]
robots = pytest.mark.parametrize("env_id, cls", ROBOTS, ids=[c.__name__ for _, c in ROBOTS])


def n_ends(cls):
    return 2 * len(cls.links)  # the first entries of C(s): capsule ends above the ground


@robots
def test_robot_passes_gymnasium_check_env(env_id, cls):
    check_env(cls(), skip_render_check=True)
    check_env(gym.make(env_id).unwrapped, skip_render_check=True)


@robots
def test_robot_state_set_then_get_round_trips(env_id, cls):
    env, rng = cls(), np.random.default_rng(0)
    lo = np.array([l.limits[0] for l in cls.links[1:]])
    hi = np.array([l.limits[1] for l in cls.links[1:]])
    for _ in range(5):
        s = cls.named_starts()["standing"] + rng.normal(0, 0.3, len(env.state))
        s[3:3 + env.n_joints] = np.clip(s[3:3 + env.n_joints], lo + 0.1, hi - 0.1)  # inside the hinge limits
        env.reset(options={"state": s})
        np.testing.assert_allclose(env.state, s, atol=1e-10)


@robots
def test_robot_constraint_forward_kinematics_matches_pymunk_and_runs_in_torch(env_id, cls):
    env = cls()
    env.reset(seed=1)
    for _ in range(30):
        env.step(env.action_space.sample())
    s = env.state
    c = cls.constraint(s[None])[0]
    ends = []
    for body, shape in zip(env.bodies, [sh for sh in env.space.shapes if sh.body is not env.space.static_body]):
        ends += [body.local_to_world(shape.b).y - shape.radius, body.local_to_world(shape.a).y - shape.radius]
    np.testing.assert_allclose(c[:n_ends(cls)], ends, atol=2e-3)  # up to the solver's joint drift
    t = torch.tensor(s, requires_grad=True)
    cls.constraint(t, torch).sum().backward()
    assert torch.isfinite(t.grad).all() and t.grad[1] != 0  # smooth in s: SLSQP can use it


@robots
def test_robot_constraint_is_positive_when_valid_and_negative_under_ground(env_id, cls):
    starts = cls.named_starts()
    standing = starts["standing"].copy()
    standing[3:3 + len(cls.links) - 1] += [0.01 * ((l.limits[0] == 0) - (l.limits[1] == 0)) for l in cls.links[1:]]
    assert cls.constraint(standing[None]).min() > 0  # strictly inside every limit, feet above ground
    assert cls.constraint(starts["supine"][None])[0, :n_ends(cls)].min() > -0.01  # resting, within 1 cm
    sunk = standing.copy()
    sunk[1] -= 0.3  # the whole body 30 cm lower: the feet are under the ground
    assert cls.constraint(sunk[None])[0, :n_ends(cls)].min() < 0


@robots
def test_robot_supine_rests_on_the_ground_and_stays_still(env_id, cls):
    env = cls()
    env.reset(options={"state": cls.named_starts()["supine"]})
    assert abs(cls.constraint(env.state[None])[0, :n_ends(cls)].min()) < 0.01  # on the ground within 1 cm
    s0, d = env.state, 3 + env.n_joints
    for _ in range(250):  # 2 s of zero torque
        env.step(np.zeros(env.n_joints))
    assert np.abs(env.state[:d] - s0[:d]).max() < 0.02
    assert np.abs(env.state[d:]).max() < 0.05


@robots
def test_robot_without_torque_falls_like_a_rag_doll_and_pd_holds_it_standing(env_id, cls):
    env = gym.make(env_id)
    obs, _ = env.reset(seed=0)
    J = env.unwrapped.n_joints
    for _ in range(250):
        obs, *_ = env.step(np.zeros(J, np.float32))
    assert obs[0] < 0.5  # torso centre down from 1.25 m
    obs, _ = env.reset(seed=0)
    gear = env.unwrapped.gears
    for t in range(1000):
        q, qd = obs[2:2 + J], obs[2 + J + 3:]
        obs, _, term, trunc, _ = env.step(np.clip((100 * (0 - q) - 5 * qd) / gear, -1, 1).astype(np.float32))
        assert obs[0] > 1.1 and not term
    assert trunc  # the 1000-step time limit


@robots
@pytest.mark.parametrize("start", ["standing", "supine"])
@pytest.mark.parametrize("saturated", [False, True])
def test_robot_is_stable_under_random_and_saturated_actions(env_id, cls, start, saturated):
    env = gym.make(env_id)
    env.reset(seed=0, options={"start": start})
    e, rng = env.unwrapped, np.random.default_rng(0)
    for _ in range(1000):
        a = rng.uniform(-1, 1, e.n_joints)
        obs, _, term, trunc, _ = env.step((np.sign(a) if saturated else a).astype(np.float32))
        assert np.all(np.isfinite(obs)) and not term
        drift = max((j.a.local_to_world(j.anchor_a) - j.b.local_to_world(j.anchor_b)).length for j in e.joints)
        assert drift < 0.01  # joints do not come apart
        assert e.constraint(e.state[None])[0, :n_ends(cls)].min() > -0.03  # nothing sinks into the ground
        if trunc:
            env.reset(options={"start": start})


@robots
def test_robot_is_deterministic_and_root_termination_is_an_option(env_id, cls):
    def run(**kw):
        env = gym.make(env_id, **kw)
        env.reset(seed=4)
        rng = np.random.default_rng(0)
        out = []
        for _ in range(200):
            obs, _, term, _, _ = env.step(rng.uniform(-1, 1, env.unwrapped.n_joints).astype(np.float32))
            out.append(obs)
            if term:
                break
        return np.array(out)
    np.testing.assert_array_equal(run(), run())
    assert len(run(root_termination=True)) < 200 == len(run())  # random actions topple it: T_0 ends early


def test_walker_push_start_moves_backwards():
    env = gym.make("RelayWalker2D-v0")
    obs, _ = env.reset(seed=0, options={"start": "pushed"})
    assert envs.Walker2D.push_speed < 0 and obs[8] == pytest.approx(envs.Walker2D.push_speed, abs=0.01)  # torso x_dot
    x0 = env.unwrapped.state[0]
    for _ in range(10):
        env.step(np.zeros(6, np.float32))
    assert env.unwrapped.state[0] < x0 - 0.05


@pytest.mark.parametrize("name", ["hopper", "walker-push", "walker", "humanoid"])
def test_every_robot_tasks_episode_ends_at_its_first_fall_once_up_and_not_while_it_lies_before(name):
    task = relay.get_task(name)
    cls = type(task.make_env().unwrapped)
    for start in ["pushed" if name == "walker-push" else "standing"] + (["supine"] if name != "humanoid" else []):
        for env, ends_at_fall in ((task.make_env(), True), (gym.make(task.make_env().spec.id), False)):  # default off
            obs, _ = env.reset(seed=0, options={"start": start})
            ups, term, trunc = [cls.up(obs[None])[0]], False, False
            while not (term or trunc):
                obs, _, term, trunc, _ = env.step(np.zeros(env.action_space.shape, np.float32))
                ups.append(cls.up(obs[None])[0])
            ups = np.array(ups)
            if ends_at_fall and ups[0]:  # no torque: it falls; that step is the last
                assert term and not ups[-1] and ups[:-1].all() and len(ups) < 200
            else:  # lying from the start (never up), or the env's default: on to the time limit
                assert trunc and not term and len(ups) == 1001 and not ups[-1]


@robots
def test_robot_renders_rgb_array(env_id, cls):
    pytest.importorskip("pygame")
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (300, 500, 3) and frame.min() < 255
    env.close()


def test_humanoid_lock_holds_a_hinge_under_full_torque_and_frees_it_when_off():
    def knee_after_full_torque(lock):  # right knee (hinge 1) driven at -1 (bending) for 0.4 s from standing
        env = gym.make("RelayPlanarHumanoid-v0", lock=lock)
        env.reset(seed=0)
        a = np.zeros(10, np.float32)
        a[1] = -1.0
        q = []
        for _ in range(50):
            obs, *_ = env.step(a)
            q.append(obs[3])
        return np.array(q)
    assert np.abs(knee_after_full_torque(("right_shin",))).max() < 0.02  # locked at the standing pose, q = 0
    ranged = knee_after_full_torque({"right_shin": (-0.3, 0.0)})
    assert ranged.min() > -0.35 and ranged.min() < -0.25  # bends as far as the range allows
    assert knee_after_full_torque(()).min() < -1.0  # the real physics: it bends freely
    env = envs.PlanarHumanoid(lock={"left_foot": (0.1, 0.1)})
    env.reset(options={"state": np.zeros(26) + np.eye(26)[1] * 1.3 + np.eye(26)[8] * 0.5})  # left ankle q = 0.5
    assert env.state[8] == pytest.approx(0.1)  # a start outside the range is clipped into it
    for bad in (("torso",), ("knee",), {"right_shin": (0.1, 0.2)}, {"right_shin": (-0.1, -0.2)}, "right_shin"):
        with pytest.raises(ValueError, match="lock"):
            envs.PlanarHumanoid(lock=bad)


def test_lateral_humanoid_passes_gymnasium_check_env_held_and_free():
    for plane in (False, True):
        check_env(envs.LateralHumanoid(plane=plane), skip_render_check=True)
    env = gym.make("RelayLateralHumanoid-v0").unwrapped
    assert env.action_space.shape == (11,) and env.observation_space.shape == (27,) and env.lock  # arms narrowed


def lean_run(plane, a_lat, steps=150, start=0.05):
    """phi per step from standing with phi = start, the planar commands 0 and a_lat(phi, phi') as the 11th."""
    env = envs.LateralHumanoid(plane=plane)
    env.reset(seed=0, options={"state": np.r_[envs.LateralHumanoid.named_starts()["standing"][:-2], start, 0.0]})
    phi, rewards = [], []
    for _ in range(steps):
        obs, r, *_ = env.step(np.r_[np.zeros(10), a_lat(*env.state[-2:])].astype(np.float32))
        phi.append(obs[-2])
        rewards.append(r)
    return np.array(phi), np.array(rewards)


def test_the_lean_falls_unless_a_lat_holds_it_and_the_plane_holds_it_whatever_a_lat_commands():
    free, _ = lean_run(False, lambda phi, phi_dot: 0.0, steps=400)
    assert free[-1] > 0.5  # the real physics: an inverted pendulum, it falls
    held, _ = lean_run(False, lambda phi, phi_dot: -2.0 * phi - 1.0 * phi_dot)
    assert np.abs(held).max() <= 0.05 + 1e-6 and abs(held[-1]) < 0.01  # a_lat's feedback brings it back
    plane_push, r_push = lean_run(True, lambda phi, phi_dot: 1.0)
    plane_none, r_none = lean_run(True, lambda phi, phi_dot: 0.0)
    np.testing.assert_array_equal(plane_push, plane_none)  # under the plane a_lat does nothing ...
    assert np.abs(plane_none[50:]).max() < 0.1 and np.std(plane_none[50:]) > 0.002  # ... phi is held, with play
    np.testing.assert_allclose(r_push - r_none, -envs.LateralHumanoid.lean_cost)  # but its command is charged
    obs = np.zeros((2, 27), np.float32)
    obs[:, 0], obs[:, -2] = 1.3, (0.4, 0.6)  # standing height, phi inside and past phi_max
    assert envs.LateralHumanoid.up(obs).tolist() == [True, False]
    assert envs.LateralHumanoid.root_failed(np.hstack([np.zeros((2, 1)), obs])).tolist() == [False, True]


def test_relay_py_humanoid_holds_node_0_on_the_plane_and_lifts_it_for_node_1():
    task = relay.humanoid_task()
    (held, free) = task.subtasks
    assert task.mode == "manual" and task.switching == "any" and held.env_kwargs == {"plane": True}
    assert free.mu is None and free.parent == 0 and free.env_kwargs == {}  # rho_1: where node 0 leaves its zone
    assert free.sigma[-2] >= 0.15 and len(task.mu_rho) == len(task.make_env().unwrapped.state) == 28
    assert task.make_env(**held.env_kwargs).unwrapped.plane and not task.make_env().unwrapped.plane


def test_the_humanoid_report_gives_the_graph_each_node_alone_and_who_is_in_control(tmp_path, capsys):
    import humanoid_lock
    task = relay.humanoid_task()
    torch.manual_seed(0)
    graph = [relay.Node(task.mu_rho0, task.sigma_rho0, None, Agent(27, 11, (8,), -1.0, 10.0), v_bar=1.0,
                        env_kwargs={"plane": True}),
             relay.Node(task.mu_rho0, task.sigma_rho0, 0, Agent(27, 11, (8,), -1.0, 10.0), v_bar=1.0)]
    relay.save_graph(task, graph, tmp_path, seed=0, mode="manual")
    humanoid_lock.alone(tmp_path, seed=0, n=3, name="humanoid")
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(":")[0].strip() for line in lines[:3]] == ["graph", "node 0 alone", "node 1 alone"]
    assert all("fall sideways" in line and "success" in line for line in lines[:3])
    assert "control switched" in lines[0] and "times per episode" in lines[0]
    assert len(lines) == 4 and lines[3].startswith("node 0 in its own env {'plane': True}: ")  # its zone on its gait
    assert "of its steps in its zone" in lines[3] and "after a hand-over" in lines[3]


def test_the_half_sigma_node_probe_changes_only_sigma_node():
    for name, built_in in (("walker", "walker"), ("walker_push", "walker-push"), ("hopper", "hopper")):
        probe, task = relay.get_task(f"{HERE / 'experiments' / 'half_sigma_node.py'}:{name}"), relay.TASKS[built_in]()
        np.testing.assert_array_equal(probe.sigma_node, task.sigma_node / 2)
        for f in dataclasses.fields(task):  # every other field that is data (arrays, numbers, configs) unchanged
            if f.name != "sigma_node" and not callable(getattr(task, f.name)):
                assert repr(getattr(probe, f.name)) == repr(getattr(task, f.name)), (name, f.name)


def walking_root_labels():
    """Alg. 3's labels as on a walking root: failures low, survivors above, and "R > R-bar" marks a random
    half of the survivors good (their returns differ by speed, which V hardly sees): a minority of 29 %."""
    rng = np.random.default_rng(0)
    return np.r_[rng.uniform(0, 800, 40), rng.uniform(900, 1300, 60)], np.r_[np.zeros(40, bool), rng.random(60) < 0.5]


def test_the_balanced_split_probe_swaps_only_alg3s_split(monkeypatch):
    monkeypatch.setattr(relay, "best_split", relay.best_split)  # put back after the test: the probe replaces it
    plain = relay.best_split
    for name, built_in in (("cartpole", "cartpole"), ("walker", "walker"), ("walker_push", "walker-push"),
                           ("hopper", "hopper"), ("humanoid", "humanoid")):
        probe, task = relay.get_task(f"{HERE / 'experiments' / 'balanced_split.py'}:{name}"), relay.TASKS[built_in]()
        for f in dataclasses.fields(task):  # the task itself unchanged
            if not callable(getattr(task, f.name)):
                assert repr(getattr(probe, f.name)) == repr(getattr(task, f.name)), (name, f.name)
    assert relay.get_task(f"{HERE / 'experiments' / 'balanced_split.py'}:pendulum").name == "pendulum"
    assert relay.best_split is not plain
    v, good = walking_root_labels()
    assert (v > plain(v, good)).sum() <= 5  # plain accuracy: "bad" for all but the top few starts
    assert 800 < relay.best_split(v, good) < 900  # balanced: the failures split from the survivors


def test_alg3_split_balanced_split_is_the_best_balanced_accuracy_and_the_probes(monkeypatch):
    import alg3_split
    def balanced_accuracy(pred, good):
        return (np.mean(pred[good]) if good.any() else 1.0) + (np.mean(~pred[~good]) if (~good).any() else 1.0)
    rng = np.random.default_rng(1)
    cases = [walking_root_labels()] + [(np.round(rng.normal(size=30), 1), rng.random(30) < p) for p in (0.2, 0.5, 0.8)]
    for v, good in cases:  # the best of every split (brute force), and the highest such V-bar
        v_bar, (_, cands) = alg3_split.balanced_split(v, good), brute_force_split(v, good)
        scores = np.array([balanced_accuracy(v > c, good) for c in cands])
        assert balanced_accuracy(v > v_bar, good) == pytest.approx(scores.max())
        assert np.array_equal(v > v_bar, v > cands[np.flatnonzero(np.isclose(scores, scores.max()))[-1]])
    monkeypatch.setattr(relay, "best_split", relay.best_split)
    relay.get_task(f"{HERE / 'experiments' / 'balanced_split.py'}:walker")  # relay.best_split is now the probe's
    assert relay.best_split is alg3_split.balanced_split and alg3_split.PLAIN is relay.best_split.plain


def test_alg3_split_reports_a_saved_node_with_its_own_threshold(kept_child):
    import alg3_split
    _, graph, _, _, _ = kept_child
    rows = alg3_split.report(graph)
    assert [r["node"] for r in rows] == [0, 1]
    for r, node in zip(rows, graph):
        v = relay.value(node, node.alg3["start_obs"])
        assert r["plain"]["zone"] == int((v > node.v_bar).sum())  # the saved V-bar is plain accuracy's
        assert r["good"] == pytest.approx(np.mean(node.alg3["good"]))


def test_the_humanoid_lock_task_narrows_node_0s_hinges_only():
    task = relay.get_task(str(HERE / "experiments" / "humanoid_lock.py"))
    (lock, none) = (st.env_kwargs for st in task.subtasks)
    assert task.mode == "manual" and task.switching == "any" and lock["lock"] and none == {}
    assert task.subtasks[1].parent == 0 and np.all(task.subtasks[1].sigma >= task.subtasks[0].sigma)
    env = task.make_env(**lock)  # node 0's physics: every narrowed start is clipped into its range
    env.reset(options={"state": task.sample_states(task.subtasks[1].mu, task.subtasks[1].sigma, 1,
                                                   np.random.default_rng(0))[0]})
    for name, (lo, hi) in lock["lock"].items():
        j = [link.name for link in envs.PlanarHumanoid.links].index(name) - 1
        assert lo - 1e-9 <= env.unwrapped.state[3 + j] <= hi + 1e-9


def test_passive_arms_charges_node_0_for_its_arm_commands_only():
    task = relay.get_task(str(HERE / "experiments" / "humanoid_lock.py") + ":passive_arms")
    a = np.r_[np.zeros(6), 0.5, -1.0, 0.25, 1.0].astype(np.float32)  # the arms' commands: shoulder, elbow, twice
    node0 = task.subtasks[0].env_kwargs
    charged, plain = task.make_env(**node0), task.make_env(**{**node0, "lock_cost": 0.0})
    (charged.reset(seed=0), plain.reset(seed=0))
    assert charged.step(a)[1] - plain.step(a)[1] == pytest.approx(-2.0 * (0.25 + 1 + 0.0625 + 1))
    assert task.subtasks[1].env_kwargs == {}  # node 1: the real physics, no charge
    with pytest.raises(ValueError, match="lock_cost"):
        envs.PlanarHumanoid(lock_cost=-1.0)
    out = relay.get_task(str(HERE / "experiments" / "humanoid_lock.py") + ":arms_out")
    arms = [3 + 6, 3 + 7, 3 + 8, 3 + 9]  # hinges 6-9 are the arms' (state [x, y, theta, q(10), ...])
    assert np.all(out.sigma_rho[arms] == 0.5) and np.all(out.sigma_rho[[13 + j for j in arms]] == 2.0)


def test_a_subtask_without_mu_starts_where_its_parent_first_leaves_its_zone(monkeypatch):
    task = relay.configured(relay.humanoid_task(), threshold_samples=2)  # 2M = 4 rollouts
    st = task.subtasks[1]
    assert st.mu is None and st.parent == 0  # the humanoid's node 1
    env = task.make_env()
    torch.manual_seed(0)
    agent = Agent(env.observation_space.shape[0], env.action_space.shape[0], (8,), 0.0, 10.0)
    node = relay.Node(task.mu_rho0, task.sigma_rho0, None, agent)
    obs = np.concatenate([o for o in relay.execute(task, [node], task.sample_states(
        task.mu_rho, task.sigma_rho, 4, np.random.default_rng(0)), 0).obs])
    node.v_bar = float(np.median(relay.value(node, obs)))  # a zone the rollouts leave and enter
    mu, sigma = relay.zone_exits(task, [node], st, seed=0, log=lambda *_: None)
    ro = relay.execute(task, [node], task.sample_states(task.mu_rho, task.sigma_rho, 4, np.random.default_rng(0)), 0,
                       states=True)
    assert relay.execute(task, [node], ro.starts[:1], 0).states[0][0] is None  # recorded only when asked for
    first = []
    for o, s in zip(ro.obs, ro.states):
        out = [t for t in range(1, len(o)) if not relay.in_zone(task, node, o[t:t + 1])[0][0]]
        if out:
            first.append(s[out[0]])
            np.testing.assert_allclose(s[out[0]][1:], o[out[0]], atol=1e-5)  # the state behind the observation
    first = np.array(first)
    assert len(first) >= 2 and mu[0] == 0.0 and sigma[0] == 0.0  # x: fixed by the box, not fitted
    np.testing.assert_allclose(mu[1:], first.mean(0)[1:])
    np.testing.assert_allclose(sigma[1:], np.maximum(first.std(0), st.sigma)[1:])
    monkeypatch.setattr(relay, "TRUST_Z", np.inf)
    with pytest.raises(relay.RelayError, match="never left its zone"):
        relay.zone_exits(dataclasses.replace(task, root_termination=None),
                         [dataclasses.replace(node, v_bar=-np.inf)], st, seed=0)  # a zone that holds every state
    with pytest.raises(relay.RelayError, match="needs a parent"):
        relay.zone_exits(task, [node], dataclasses.replace(st, parent=None), seed=0)


def test_an_episode_is_written_as_a_gif(tmp_path):
    pytest.importorskip("pygame")
    pytest.importorskip("PIL")
    env = gym.make("RelayHopper-v0", render_mode="rgb_array")
    steps = envs.record_episode(env, lambda obs: np.zeros(3, np.float32), tmp_path / "e.gif", max_steps=20, seed=0)
    assert steps == 20 and (tmp_path / "e.gif").read_bytes()[:6] == b"GIF89a"


@robots
def test_robot_passive_energy_never_grows(env_id, cls):
    """Zero torque: gravity, contacts, limits and damping may only take energy away."""
    env = cls()
    env.reset(seed=0)

    def energy():
        return sum(0.5 * b.mass * b.velocity.length ** 2 + 0.5 * b.moment * b.angular_velocity ** 2
                   + 9.81 * b.mass * b.position.y for b in env.bodies)

    e0, worst = energy(), -np.inf
    for _ in range(500):
        env.step(np.zeros(env.n_joints))
        worst = max(worst, energy() - e0)
    assert worst < 0.01 * e0  # no energy appears from nowhere (1 % slack for contact slop)


class NaNAfter(gym.Wrapper):
    """Pendulum whose observations turn NaN after `k` steps: a simulator blowing up."""

    def __init__(self, env, k):
        super().__init__(env)
        self.k, self.t = k, 0

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        self.t += 1
        return (obs * np.nan if self.t > self.k else obs), r, term, trunc, info


def test_cli_stops_on_nan_with_a_message_and_keeps_finished_nodes(tmp_path, capsys, monkeypatch):
    task = pendulum_task()
    good = relay.learn_relay_networks(task, tmp_path, seed=0, max_nodes=1, log=lambda *_: None)
    task.make_env = lambda: NaNAfter(gym.make("Pendulum-v1"), 40)
    task.schedule.success_target = 2.0  # never met: Alg. 1 goes on to train node 1, which meets the NaN
    monkeypatch.setitem(relay.TASKS, "pendulum", lambda: task)
    assert relay.main(["pendulum", "--out", str(tmp_path), "--resume"]) == 1
    err = capsys.readouterr().err
    assert "non-finite observation" in err and "saved" in err and len(err.strip().splitlines()) == 1
    kept = relay.load_graph(task, tmp_path, seed=0)
    assert len(kept) == len(good) == 1 and kept[0].v_bar == good[0].v_bar


# ------------------------------------------------------------------ MANUAL mode, non-parent switching, video
def recording_cartpole(record):
    """make_env for the real cartpole that calls record(options) for each env made; a "tag" option is only recorded."""
    def make_env(**kw):
        record(dict(kw))
        return gym.make("RelayCartpoleSwingUp-v0", disable_env_checker=True, **{k: v for k, v in kw.items()
                                                                             if k != "tag"})
    return make_env


def test_manual_mode_trains_the_listed_subtasks_under_their_env_options(tmp_path):
    made = []
    make_env = recording_cartpole(made.append)  # remembers which options each env was made with
    child_mu = np.array([0.0, 1.5, 0.0, 0.0])
    task = small_task(make_env=make_env, success_target=2.0, root_steps=128, subtasks=[
        relay.Subtask(np.zeros(4), np.full(4, 0.1), None, {"tag": "root"}),
        relay.Subtask(child_mu, np.full(4, 0.2), 0, {"tag": "child"})])
    graph = relay.learn_relay_networks(task, tmp_path, seed=0, log=lambda *_: None, mode="manual", max_nodes=5)
    assert len(graph) == 2 and graph[1].parent == 0  # the listed subtasks, however many nodes are allowed
    np.testing.assert_array_equal(graph[1].mu, child_mu)  # rho_1 as listed, not from Eq. 3
    assert graph[0].samples == 128 and graph[0].env_kwargs == {"tag": "root"}
    assert {"tag": "child"} in made and {} in made  # trained in its own env; the graph evaluated in the original
    loaded = relay.load_graph(task, tmp_path, seed=0, mode="manual")
    assert [n.env_kwargs for n in loaded] == [{"tag": "root"}, {"tag": "child"}]
    with pytest.raises(relay.RelayError, match="manual graph"):
        relay.load_graph(task, tmp_path, seed=0, mode="auto")
    with pytest.raises(relay.RelayError, match="no subtasks"):
        relay.learn_relay_networks(small_task(subtasks=None), tmp_path / "x", mode="manual")


def test_a_node_is_trained_and_checked_in_its_subtasks_env(tmp_path):
    events = []  # env creations and log lines, in order
    task = small_task(make_env=recording_cartpole(lambda kw: events.append(("env", kw))), success_target=2.0, subtasks=[
        relay.Subtask(np.zeros(4), np.full(4, 0.1), None, {"tag": "root"})])
    relay.learn_relay_networks(task, tmp_path, seed=0, log=lambda line: events.append(("log", line)),
                               mode="manual", max_nodes=1)
    first_check = next(i for i, (kind, text) in enumerate(events) if kind == "log" and "chain success" in text)
    assert {"tag": "root"} in [e[1] for e in events[:first_check] if e[0] == "env"]  # PPO trained in its own env
    n = task.schedule.node_eval_episodes
    assert events[first_check - n:first_check] == [("env", {"tag": "root"})] * n  # its check: one per start


def test_non_parent_switching_goes_to_the_highest_value_when_the_state_leaves_the_zone():
    task = relay.cartpole_task()
    graph = two_node_graph(task, 0.0)  # V_0 increases with cos(theta); V_1 is its mirror image
    graph[1].agent = value_agent(5, 1, feature=1, scale=-100.0)
    # V-bar_0 at theta = 2 (cos < 0): wherever V_0 <= V-bar_0, V_1 = -V_0 is the highest value
    graph[0].v_bar = float(relay.value(graph[0], task.obs_of_state(np.array([[0, 2.0, 0, 0]])).astype(np.float32))[0])
    graph[1].v_bar = -1e9  # node 1 is always inside its zone
    start = np.array([[0.0, 0.3, 0.0, 4.0]])  # the pole falls away from upright
    parent_only = relay.execute(task, graph, start, seed=0, start_node=0)
    assert np.all(parent_only.active[0] == 0)  # a root has no parent: it keeps control
    task.switching = "any"
    ro = relay.execute(task, graph, start, seed=0, start_node=0)
    obs, active = ro.obs[0], ro.active[0]
    zone0 = relay.in_zone(task, graph[0], obs)[0]
    left = int(np.argmax(~zone0))
    assert left > 0 and np.all(active[:left] == 0) and active[left] == 1  # switched the step it left
    back = np.flatnonzero((active[:-1] == 1) & (active[1:] == 0)) + 1
    assert len(back) and np.all(zone0[back])  # and back to node 0 by the parent rule, inside its zone
    np.testing.assert_array_equal(active == 1, ~zone0)
    assert np.all(relay.execute(task, graph[:1], start, seed=0).active[0] == 0)  # one node: nothing to switch to


def test_a_state_that_ends_the_roots_episode_is_outside_its_zone():
    task = relay.cartpole_task()
    graph = two_node_graph(task, v_bar=-1e9)  # every V_0 is above V-bar_0 ...
    obs = task.obs_of_state(np.array([[0, 0.5, 0, 0], [0, 2.0, 0, 0]])).astype(np.float32)
    zone, _ = relay.in_zone(task, graph[0], obs)
    assert zone.tolist() == [True, False]  # ... but below horizontal T_0 would end the root's episode
    handed, bonus = relay.relay_hook(task, graph, 1)(obs)
    assert handed.tolist() == [True, False] and bonus[1] == 0
    assert relay.in_zone(relay.configured(task, root_termination=None), graph[0], obs)[0].all()  # ONE: no T_0


@pytest.mark.parametrize("env_id, cls", ROBOTS[:2])
def test_robot_valid_state_rests_on_the_ground_inside_the_limits(env_id, cls):
    rng = np.random.default_rng(0)
    s = cls.named_starts()["supine"] + rng.normal(0, 0.5, (20, len(cls.named_starts()["supine"])))
    v = cls.valid_state(s)
    c = cls.resting_constraint(v)
    assert c.min() > -1e-9  # C(s) >= 0 and "resting on the ground"
    assert np.abs(cls.constraint(v)[:, :n_ends(cls)].min(1)).max() < 1e-9  # the lowest point touches the ground
    changed = [1, *range(3, 3 + len(cls.links) - 1)]  # the height and the hinge angles
    np.testing.assert_array_equal(np.delete(v, changed, 1), np.delete(s, changed, 1))  # the rest is kept
    t = torch.tensor(v[0], requires_grad=True)
    cls.resting_constraint(t, torch)[-1].backward()  # differentiable for Eq. 3
    assert torch.isfinite(t.grad).all() and t.grad[1] < 0


def test_robot_success_needs_getting_up_not_falling_and_moving_forward():
    task = relay.TASKS["hopper"]()
    T, i_xdot = 1001, len(envs.Hopper.links) + 1
    obs = np.zeros((T, 11))
    obs[:, 0], obs[:, i_xdot] = 1.2, 1.0  # upright all along, 1 m/s: 8 m
    assert task.success(obs, False) and not task.success(obs, True)
    lying = obs.copy()
    lying[:, 0] = 0.2
    assert not task.success(lying, False)
    gets_up = obs.copy()
    gets_up[:500, 0] = 0.2
    assert task.success(gets_up, False)  # up at 4 s, then 4 m forward
    falls = gets_up.copy()
    falls[800, 1] = 1.0  # tilted beyond the root's bound after getting up
    assert not task.success(falls, False)
    still = gets_up.copy()
    still[:, i_xdot] = 0.1  # 0.4 m after getting up
    assert not task.success(still, False)
    assert task.measures["distance"](obs) == pytest.approx(1000 * 1.0 * envs.Hopper.dt)
    dt = envs.Hopper.dt
    assert task.measures["time_up"](obs) == pytest.approx(1001 * dt) and task.measures["time_up"](lying) == 0.0
    assert task.measures["time_up"](gets_up) == pytest.approx(501 * dt) and task.measures["time_up"](falls) == pytest.approx(300 * dt)
    passes = gets_up.copy()
    passes[100:110, 0] = 1.2  # passing through the bounds on the way up: the longest stretch counts
    assert task.measures["time_up"](passes) == pytest.approx(501 * dt)


def test_a_get_up_succeeds_only_if_the_torso_stays_up_from_the_first_time_it_is_up():
    cls = envs.Walker2D
    success, T, i_xdot = cls.success_rule(), 1001, len(cls.links) + 1
    lying = np.zeros((T, 17))
    lying[:, 0], lying[:, i_xdot] = 0.2, 1.0
    up_for_good = lying.copy()
    up_for_good[300:, 0] = 1.2  # gets up at 2.4 s and walks 5.6 m
    assert success(up_for_good, False) and not success(up_for_good, True) and not success(lying, False)
    swing = up_for_good.copy()
    swing[200:210, 0] = 1.2  # through the bounds for 0.08 s first, then down again: a fall
    assert not success(swing, False)
    up_late = lying.copy()
    up_late[900:, 0] = 1.2  # up only for the last 0.8 s: 0.8 m forward
    assert not success(up_late, False)
    flip = up_for_good.copy()
    flip[:300, 0] = 1.2
    flip[9:55, 0], flip[9:55, 1] = 0.3, 3.0  # pushed: up, then over on its back within 0.07 s, up again at 0.44 s
    assert not success(flip, False)


def test_a_nodes_checks_judge_by_the_tasks_success():
    # a success that never holds: the node trains to its budget; one that always holds: it is done
    # after two checks (its bar, twice in a row)
    samples = {}
    for holds in (False, True):
        task = small_task(success=lambda obs, failed, holds=holds: holds, node_eval_every=1, root_steps=128 * 6,
                          node_success=0.5)
        node = relay.train_node(task, [], task.mu_rho0, task.sigma_rho0, None, seed=0, log=lambda *_: None)
        samples[holds] = (node.samples, node.done)
    assert samples == {False: (128 * 6, False), True: (128 * 2, True)}


def run_script(script, *args):
    return subprocess.run([sys.executable, str(HERE / "experiments" / script), *args], capture_output=True,
                          text=True, cwd=HERE, timeout=300)



def test_every_experiment_script_says_how_to_run_it(capsys):
    import seeds
    import humanoid_lock
    for main in (baselines.main, render.main, chains.main, failures.main, humanoid_lock.main,
                 seeds.parse_args):  # (seeds.main also installs a SIGTERM handler)
        try:
            code = main(["--help"])
        except SystemExit as e:  # argparse's --help
            code = e.code
        assert code == 0 and "usage" in capsys.readouterr().out.lower(), main.__module__

def test_seeds_refuses_the_relay_arguments_it_sets_itself(capsys):
    import seeds
    for own in ("--seed=3", "--out", "--res", "--evaluate"):  # argparse's prefixes count too
        with pytest.raises(SystemExit) as e:
            seeds.parse_args(["cartpole", "--seeds", "0", "--", own])
        assert e.value.code == 2 and "sets --seed, --out and --resume itself" in capsys.readouterr().err, own
    assert seeds.parse_args(["cartpole", "--seeds", "0", "--", "--episodes", "8"])[1] == ["--episodes", "8"]

def test_render_script_draws_the_graph_with_the_node_in_control(tmp_path):
    pytest.importorskip("pygame")
    PIL = pytest.importorskip("PIL.Image")
    task = relay.cartpole_task()
    graph = two_node_graph(task, 0.0)
    graph[0].v_bar = float(relay.value(graph[0], task.obs_of_state(np.array([[0, 0.5, 0, 0]])).astype(np.float32))[0])
    relay.save_graph(task, graph, tmp_path, seed=0)
    p = run_script("render.py", "cartpole", str(tmp_path), "--episodes", "2", "--gif")
    assert p.returncode == 0 and "graph.gif" in p.stdout, p.stderr
    assert (tmp_path / "graph.png").read_bytes()[:4] == (tmp_path / "rollouts.png").read_bytes()[:4] == b"\x89PNG"
    gif = PIL.open(tmp_path / "graph.gif")
    assert gif.n_frames > 100  # 400 steps, every 2nd
    corner = np.array(gif.convert("RGB"))[2, 2]  # the frame's border has the colour of the node in control
    assert tuple(corner) in [render.NODE_COLOURS[0], render.NODE_COLOURS[1]]
    p = run_script("render.py", "cartpole", str(tmp_path / "nothing"))
    assert p.returncode == 2 and "does not exist" in p.stderr and "Traceback" not in p.stderr


# ------------------------------------------------------------------ baselines and analyses (paper, Experiments)
def tiny_compare_task():
    return small_task(success_target=2.0)  # never done: every run builds max_nodes = 2 nodes


@pytest.fixture(scope="module")
def comparison(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    task = tiny_compare_task()
    table = baselines.compare(task, out, [0], every=128, episodes=3, log=lambda *_: None)
    return task, out, table


@pytest.mark.xdist_group("comparison")  # one module fixture, built once on one worker
def test_every_baseline_trains_and_records_a_testing_curve(comparison):
    task, out, table = comparison
    assert list(table) == list(baselines.METHODS)
    lines = (out / "curves.csv").read_text().splitlines()
    assert lines[0] == "method,seed,samples,mean_return,success_rate"
    rows = [l.split(",") for l in lines[1:]]
    for m in baselines.METHODS:
        samples = [int(r[2]) for r in rows if r[0] == m]
        assert len(samples) >= 3 and samples == sorted(samples)  # a curve, in training order
        assert all(0.0 <= float(r[4]) <= 1.0 for r in rows if r[0] == m)
    auto_samples = table["AUTO"]["samples"][0]
    assert table["ONE"]["samples"][0] == table["CL"]["samples"][0] == table["NR"]["samples"][0] == auto_samples
    if pytest.importorskip("matplotlib"):
        assert (out / "curves.png").read_bytes()[:4] == b"\x89PNG"
    assert json.loads((out / "summary.json").read_text())["MANUAL"]["nodes"] == [3]  # the listed subtasks


@pytest.mark.xdist_group("comparison")  # one module fixture, built once on one worker
def test_one_has_as_many_hidden_neurons_as_the_whole_graph(comparison):
    task, out, table = comparison
    auto = relay.load_graph(task, out / "seed0" / "auto", 0)
    one = relay.load_graph(task, out / "seed0" / "one", 0)
    assert sum(one[0].agent.hidden) == sum(sum(n.agent.hidden) for n in auto)
    assert baselines.one_hidden(relay.cartpole_task(), [auto[0]] * 3, 1.5) == (288, 288)  # 3 nodes of 64, 150 %


@pytest.mark.xdist_group("comparison")  # one module fixture, built once on one worker
def test_nr_pays_no_bonus_never_hands_over_and_runs_the_highest_value(comparison):
    task, out, _ = comparison
    auto = relay.load_graph(task, out / "seed0" / "auto", 0)
    nr = relay.load_graph(task, out / "seed0" / "nr", 0)
    assert [n.parent for n in nr] == [None, None]
    assert [n.samples for n in nr] == [n.samples for n in auto]
    np.testing.assert_array_equal(nr[1].mu, auto[1].mu)  # AUTO's rho_k
    obs = task.obs_of_state(task.sample_states(task.mu_rho, task.sigma_node, 16, np.random.default_rng(0)))
    end, bonus = relay.relay_hook(baselines.full_budget(task), nr, 1)(obs.astype(np.float32))  # NR's own task
    assert not end.any() and np.all(bonus == 0)
    ro = relay.execute(relay.configured(task, switching="max"), nr, task.mu_rho[None], seed=0)
    v = np.stack([relay.value(n, ro.obs[0]) for n in nr])
    np.testing.assert_array_equal(ro.active[0], np.argmax(v, 0))  # every step, the highest V


def test_cl_is_one_policy_warm_started_through_the_stages(tmp_path):
    task = tiny_compare_task()
    auto = relay.learn_relay_networks(task, tmp_path, seed=0, log=lambda *_: None)
    seen, mus = [], []
    real = baselines.train_node

    def spy(*a, **kw):  # the real train_node, recording which agent and rho_k each stage starts from
        seen.append(kw.get("agent"))
        mus.append(a[2])
        return real(*a, **kw)
    baselines.train_node = spy
    try:
        cl = baselines.train_cl(task, auto, seed=0, log=lambda *_: None)
    finally:
        baselines.train_node = real
    assert len(cl) == 1 and cl[0].samples == sum(n.samples for n in auto)
    assert seen[0] is None and seen[1] is cl[0].agent  # stage 1 continued stage 0's policy
    assert [m.tolist() for m in mus] == [n.mu.tolist() for n in auto]  # rho_0, ..., rho_K in that order


@pytest.mark.xdist_group("comparison")  # one module fixture, built once on one worker
def test_confusion_matrices_before_and_after_the_value_regression(comparison):
    task, out, _ = comparison
    matrices = json.loads((out / "seed0" / "auto" / "confusion.json").read_text())
    graph = relay.load_graph(task, out / "seed0" / "auto", 0)
    assert len(matrices) == len(graph)
    for k in range(len(graph)):
        for when in ("before", "after"):
            m = np.array(matrices[str(k)][when]["matrix"])
            assert m.sum() == 100 and matrices[str(k)][when]["accuracy"] == pytest.approx(np.trace(m) / m.sum())
    assert matrices[str(len(graph) - 1)]["after"]["v_bar"] == graph[-1].v_bar  # (a parent's V-bar moves on later)
    rows = baselines.confusion_report(task, out, [0], 128, 3, out / "conf", log=lambda *_: None)
    assert {r["when"] for r in rows} == {"before", "after"} and (out / "conf" / "confusion.csv").exists()



def test_confusion_matrices_before_use_the_value_net_from_before_the_regression():
    task = small_task(threshold_samples=8)
    train, data = relay.train_node, relay.regression_data
    with baselines.recording_confusion(8) as matrices:
        node = relay.train_node(task, [], task.mu_rho0, task.sigma_rho0, None, seed=0, log=lambda *_: None)
    assert (relay.train_node, relay.regression_data) == (train, data)  # relay is given back afterwards
    before, after = matrices[0]["before"], matrices[0]["after"]
    assert after["v_bar"] == node.v_bar and before["v_bar"] != after["v_bar"]  # each V has its own threshold
    assert np.sum(before["matrix"]) == np.sum(after["matrix"]) == 8
    assert before["matrix"] != after["matrix"] or before["accuracy"] == after["accuracy"]
    ro = relay.rollout_node(task, [node], 0, task.sample_states(node.mu, math.sqrt(1.5) * node.sigma, 8,
                                                                np.random.default_rng(5)), 5)
    pred, ok = relay.value(node, ro.start_obs) > node.v_bar, ~ro.failed  # "after" is V_k as it was handed out
    assert after["matrix"] == [[int(np.sum(pred & ok)), int(np.sum(pred & ~ok))],
                               [int(np.sum(~pred & ok)), int(np.sum(~pred & ~ok))]]


def test_cli_analyses_reject_bad_input_with_exit_code_2(capsys):
    for args, message in [(["compare", "cartpole", "--methods", "AUTO,FOO"], "unknown method"),
                          (["alpha", "cartpole", "--alphas", "x"], "comma-separated"),
                          (["compare", "hopper", "--methods", "MANUAL"], "no subtasks")]:
        code, err = in_process(baselines.main, args, capsys)
        assert code == 2 and message in err and "Traceback" not in err, err


def test_a_root_that_spends_its_budget_keeps_its_last_update_not_its_best_check():
    """Alg. 1 line 5: the root is PolicySearch's policy; keep-best is for children (they peak, then exploit V)."""
    calls = {"n": 0}

    def success(obs, failed):  # the first check's 2 episodes succeed, nothing after: the best check is update 1
        calls["n"] += 1
        return calls["n"] <= 2
    task = small_task(success=success, node_eval_every=1, root_steps=384)  # 3 updates of 128
    snapshots = {}
    graph = []
    on_update = lambda samples: snapshots.setdefault(samples, [p.detach().clone() for p in graph[0].agent.pi.parameters()])
    node = relay.train_node(task, graph, task.mu_rho0, task.sigma_rho0, None, seed=0, log=lambda *_: None,
                            on_update=on_update)
    assert node.samples == 384 and not node.done
    for last, now in zip(snapshots[384], node.agent.pi.parameters()):
        torch.testing.assert_close(last, now)  # the policy after update 3, the last ...
    assert any((a != b).any() for a, b in zip(snapshots[128], node.agent.pi.parameters()))  # ... not update 1's


def test_a_node_is_done_after_two_checks_in_a_row_at_its_bar():
    calls = {"n": 0}

    def half(obs, failed):  # one of each check's 2 episodes succeeds: 50 % at every check
        calls["n"] += 1
        return calls["n"] % 2 == 1
    for bar, updates in ((0.5, 2), (0.95, 6)):  # 50 % twice in a row meets 0.5; 0.95 is never met: the whole budget
        task = small_task(success=half, node_eval_every=1, root_steps=128 * 6, node_success=bar)
        node = relay.train_node(task, [], task.mu_rho0, task.sigma_rho0, None, seed=0, log=lambda *_: None)
        assert (node.samples, node.done) == (128 * updates, bar == 0.5)


def test_handover_regression_targets_are_the_parents_return_after_the_handover():
    task = relay.cartpole_task()
    graph = two_node_graph(task, 0.0)
    graph[0].v_bar = float(relay.value(graph[0], task.obs_of_state(np.array([[0, 1.0, 0, 0]])).astype(np.float32))[0])
    ro = relay.execute(task, graph, np.array([[0, 1.5, 0, -6.0], [0, -1.5, 0, 6.0]]), seed=0, start_node=1)
    X, Y = relay.handover_targets(task, graph, 1, ro)
    gamma, i = task.ppo.gamma, 0
    for obs, act, rew in zip(ro.obs, ro.active, ro.rewards):
        t = int(np.argmax(act != 1))
        n = len(rew) - t
        np.testing.assert_array_equal(X[i:i + n], obs[t:len(rew)])  # the root's steps, to the time limit
        expected = np.sum(rew[t:] * gamma ** np.arange(n)) + gamma ** n * relay.value(graph[0], obs[-1:])[0]
        assert Y[i] == pytest.approx(expected, rel=1e-9)  # bootstrapped at the cut
        i += n
    assert i == len(X) == len(Y)  # both rollouts handed over


def test_handover_regression_refits_the_parent_while_the_child_trains(tmp_path):
    task = small_task(success_target=2.0, node_steps=512)
    graph = relay.learn_relay_networks(task, tmp_path / "a", seed=0, log=lambda *_: None, max_nodes=1)
    before = [p.detach().clone() for p in graph[0].agent.v.parameters()]
    pi_before = [p.detach().clone() for p in graph[0].agent.pi.parameters()]
    # the resumed run's line-10 check of node 0 (4 episodes), then node 1's checks: 0 % at update 2, 100 % at 4
    task.success = planned(*[False] * 4, False, False, True, True)
    graph = relay.learn_relay_networks(task, tmp_path / "a", seed=0, resume=True, log=lambda *_: None)
    assert len(graph) == 2
    assert any((a != b).any() for a, b in zip(before, graph[0].agent.v.parameters()))  # V_0 was refitted ...
    for a, b in zip(pi_before, graph[0].agent.pi.parameters()):
        torch.testing.assert_close(a, b)  # ... pi_0 was not


def planned(*outcomes):
    """A success test that gives these outcomes, one per episode it judges, then False: checks
    whose rates the test sets, whatever the tiny policies do."""
    it = iter(outcomes)
    return lambda obs, failed: next(it, False)


@pytest.mark.xdist_group("comparison")  # one module fixture, built once on one worker
def test_alpha_sweep_reuses_the_comparison_and_shares_its_root(comparison):
    task, out, table = comparison
    rows = baselines.alpha_sweep(task, out / "alpha", [0], [0.0, task.alpha], 128, 3, log=lambda *_: None,
                             compare_out=out)
    by_alpha = {r["alpha"]: r for r in rows}
    assert by_alpha[task.alpha]["final_return"] == table["AUTO"]["final_return"][0]  # the same run
    auto = relay.load_graph(task, out / "seed0" / "auto", 0)
    a0 = relay.load_graph(task, out / "alpha" / "alpha0" / "seed0", 0)
    obs = task.obs_of_state(task.sample_states(task.mu_rho0, task.sigma_rho0, 8, np.random.default_rng(0)))
    np.testing.assert_array_equal(auto[0].agent.act(obs.astype(np.float32)), a0[0].agent.act(obs.astype(np.float32)))
    assert (out / "alpha" / "alpha.csv").read_text().startswith("alpha,seed,samples,final_return,final_success")


def test_handover_targets_bootstrap_where_a_non_parent_switch_cuts_the_parent():
    task = relay.configured(relay.cartpole_task(), switching="any")
    graph = two_node_graph(task, 0.0)
    graph[1].agent = value_agent(5, 1, feature=1, scale=-100.0)
    graph[0].v_bar = float(relay.value(graph[0], task.obs_of_state(np.array([[0, 2.0, 0, 0]])).astype(np.float32))[0])
    graph[1].v_bar = -1e9
    ro = relay.execute(task, graph, np.array([[0.0, 0.3, 0.0, 4.0]]), seed=0, start_node=0)
    X, Y = relay.handover_targets(task, graph, 1, ro)  # the root's first stretch, until it switches to node 1
    obs, act, rew = ro.obs[0], ro.active[0], ro.rewards[0]
    end = int(np.argmax(act == 1))
    assert len(X) == end > 0
    cut = task.ppo.gamma * relay.value(graph[0], obs[end:end + 1])[0]
    assert Y[-1] == pytest.approx(rew[end - 1] + cut, rel=1e-9)  # bootstrapped, not a failure's 0


# ------------------------------------------------------------------ Alg. 2: multiple chains and merging (Appendix A)
def test_angle_differences_wrap_so_hanging_at_pi_and_minus_pi_is_one_state():
    task = relay.cartpole_task()
    np.testing.assert_allclose(task.difference(np.array([0, math.pi - 0.1, 0, 0]), np.array([0, -math.pi + 0.1, 0, 0])),
                               [0, -0.2, 0, 0], atol=1e-12)
    t = task.difference(torch.tensor([0.0, -3.0, 1.0, 0.0], dtype=torch.float64), torch.tensor(task.mu_rho), torch)
    assert float(t[1]) == pytest.approx(2 * math.pi - 3.0 - math.pi) and float(t[2]) == 1.0


def test_eq3_distance_term_wraps_angles():
    task = relay.cartpole_task()
    V = lambda s: 0.0 * s.sum()  # noqa: E731  a flat V: Eq. 3 is the distance term alone
    x0 = np.array([0.0, -2.5, 0.0, 0.0])  # leaning right, far below horizontal
    wrapped, _ = relay.next_mu_rho(V, -1.0, x0, task.mu_rho, w=1.0, difference=task.difference)
    plain, _ = relay.next_mu_rho(V, -1.0, x0, task.mu_rho, w=1.0)
    assert wrapped[1] == pytest.approx(-math.pi, abs=1e-3)  # hanging, reached on its own side
    assert plain[1] == pytest.approx(math.pi, abs=1e-3)  # unwrapped: dragged 2 pi round to +pi


def test_kl_of_identical_gaussians_is_zero_and_triggers_a_merge_a_far_rho_does_not():
    task = relay.cartpole_task()
    mu, sigma = np.array([0.0, 2.5, 0.0, -1.0]), task.sigma_node
    assert relay.kl_gaussians(task, mu, sigma, mu, sigma) == 0.0
    d = np.array([0.0, 0.4, 0.0, 0.0])  # equal covariances: half the squared Mahalanobis distance
    assert relay.kl_gaussians(task, mu, sigma, mu + d, sigma) == pytest.approx(0.5 * (0.4 / sigma[1]) ** 2)
    graph = [relay.Node(task.mu_rho0, task.sigma_rho0, None, None, chain=0),
             relay.Node(mu, sigma, 0, None, chain=0),
             relay.Node(-mu, sigma, None, None, chain=1)]
    j, kl = relay.nearest_node(task, graph, mu.copy(), sigma, chain=1)
    assert (j, kl) == (1, 0.0) and kl < task.alg2.merge_epsilon
    j, kl = relay.nearest_node(task, graph, np.array([0.0, -1.0, 0.0, 4.0]), sigma, chain=1)
    assert kl > task.alg2.merge_epsilon  # far from every node of chain 0: no merge
    assert relay.nearest_node(task, graph, mu, sigma, chain=0) is None  # a chain never merges into itself



def test_kl_is_the_closed_form_for_gaussians_of_different_widths_with_angles_wrapped():
    task = relay.cartpole_task()  # theta (entry 1) is an angle
    mu0, s0 = np.array([0.1, math.pi - 0.1, 0.0, 1.0]), np.array([0.3, 0.8, 0.5, 1.5])
    mu1, s1 = np.array([-0.2, -math.pi + 0.1, 0.5, 0.0]), np.array([0.6, 0.4, 0.5, 3.0])
    d = np.array([0.3, -0.2, -0.5, 1.0])  # mu0 - mu1, theta wrapped: pi - 0.1 is 0.2 from -pi + 0.1
    expected = float(torch.distributions.kl_divergence(torch.distributions.Normal(torch.tensor(d), torch.tensor(s0)),
                                                       torch.distributions.Normal(torch.zeros(4), torch.tensor(s1))).sum())
    assert relay.kl_gaussians(task, mu0, s0, mu1, s1) == pytest.approx(expected, rel=1e-9)

def test_kl_is_finite_on_robot_states_whose_x_entry_has_no_spread():
    # the robots' rho_k fix x and y (std 0); found by `hopper --chains 2`, where every D_KL was NaN and
    # nothing could merge
    task = relay.TASKS["hopper"]()
    mu, sigma = task.mu_rho0, task.sigma_node
    assert sigma[0] == 0.0
    assert relay.kl_gaussians(task, mu, sigma, mu, sigma) == 0.0
    d = np.zeros_like(mu)
    d[2] = 0.1  # torso pitch, std 0.2: 1/2 (0.1 / 0.2)^2
    assert relay.kl_gaussians(task, mu, sigma, mu + d, sigma) == pytest.approx(0.125)
    moved = mu + d
    moved[:2] = [5.0, 0.3]  # x and y have no spread (valid_state sets y): left out
    assert relay.kl_gaussians(task, mu, sigma, moved, sigma) == pytest.approx(0.125)
    assert relay.kl_gaussians(task, mu, sigma, mu, np.where(sigma == 0, 0.1, sigma)) == math.inf
    graph = [relay.Node(mu, sigma, None, None, chain=0)]
    assert relay.nearest_node(task, graph, mu + d, sigma, chain=1) == (0, pytest.approx(0.125))


def merged_graph(task):
    """Chain 0: root 0 <- node 1; chain 1: root 2 <- edge 3, a merge edge of node 1 (its rho,
    relaying to root 2). The roots' V rises with cos(theta) and they take over above V at theta = 1."""
    roots = [relay.Node(task.mu_rho0, task.sigma_rho0, None, value_agent(5, 1, feature=1), chain=c)
             for c in (0, 1)]
    v_bar = float(relay.value(roots[0], task.obs_of_state(np.array([[0, 1.0, 0, 0]])).astype(np.float32))[0])
    for r in roots:
        r.v_bar = v_bar
    node1 = relay.Node(task.mu_rho, task.sigma_node, 0, value_agent(5, 1, feature=2, scale=100.0), chain=0)
    edge3 = relay.Node(task.mu_rho, task.sigma_node, 2, value_agent(5, 1, feature=2, scale=-100.0), chain=1, edge_of=1)
    return [roots[0], node1, roots[1], edge3]


def test_a_merged_node_executes_through_either_parent():
    task = relay.cartpole_task()
    graph = merged_graph(task)
    starts = np.array([[0, 1.5, 0, -6.0], [0, -1.5, 0, 6.0]])  # swinging up through |theta| = 1, either side
    ro = relay.execute(task, graph, starts, seed=0)
    # by value: V_1 rises with sin(theta), V_3 falls with it, so each side takes its own edge
    assert [a[0] for a in ro.active] == [1, 3]
    assert set(ro.active[0]) == {1, 0} and set(ro.active[1]) == {3, 2}  # ... and ends at that edge's root
    task.alg2.edge_choice = "random"
    ro = relay.execute(task, graph, np.repeat(starts[:1], 16, 0), seed=0)
    first = [int(a[0]) for a in ro.active]
    assert set(first) == {1, 3}  # either edge, by chance
    for a in ro.active:
        assert set(a) == ({1, 0} if a[0] == 1 else {3, 2})  # each path leads to its own root


def test_a_chain_after_the_junction_runs_the_earlier_chains_nodes_then_its_merge_edge():
    task = relay.cartpole_task()
    graph = merged_graph(task)
    graph[1].v_bar = -1e9  # node 4 below the junction hands over to node 1 at once
    graph.append(relay.Node(task.mu_rho, task.sigma_node, 1, value_agent(5, 1, feature=1), chain=0))
    assert chains.chain_entries(graph, 0) == [0, 1, 4] and chains.chain_entries(graph, 1) == [2, 3, 4]
    start = np.array([[0, 1.5, 0, -6.0]])  # by value node 1 would keep its own edge here
    first = relay.execute(task, graph, start, 0, start_node=4, among=chains.chain_entries(graph, 0)).active[0]
    second = relay.execute(task, graph, start, 0, start_node=4, among=chains.chain_entries(graph, 1)).active[0]
    assert first[0] == 1 and set(first) == {1, 0}  # chain 0 keeps node 1's own edge to root 0
    assert second[0] == 3 and set(second) == {3, 2}  # chain 1 takes the merge edge at the junction


def test_save_load_keeps_chains_and_merge_edges(tmp_path):
    task = relay.cartpole_task()
    graph = merged_graph(task)
    relay.save_graph(task, graph, tmp_path, seed=0, merge=True)
    loaded = relay.load_graph(task, tmp_path, seed=0)
    assert [(n.parent, n.chain, n.edge_of) for n in loaded] == [(None, 0, None), (0, 0, None), (None, 1, None), (2, 1, 1)]
    starts = np.array([[0, 1.5, 0, -6.0], [0, -1.5, 0, 6.0]])
    a, b = relay.execute(task, graph, starts, 0), relay.execute(task, loaded, starts, 0)
    for x, y in zip(a.active, b.active):
        np.testing.assert_array_equal(x, y)


def test_alg2_merges_the_second_chain_into_the_first_and_ends_it(tmp_path):
    task = small_task(success_target=2.0, merge_epsilon=1e9, max_nodes=3)  # every proposal is "close": merge at once
    lines = []
    graph = relay.learn_relay_networks(task, tmp_path / "merge", seed=0, chains=2, log=lines.append)
    # chain 0: root 0 <- 1 <- 2 (max_nodes 3); chain 1: root 3, then Eq. 3's first proposal is within
    # epsilon of a chain-0 node N~ (line 16): one edge from rho_N~ to node 3 (lines 17-19), and the chain
    # ends there (line 20), one node short of max_nodes
    assert [(n.chain, n.parent) for n in graph[:4]] == [(0, None), (0, 0), (0, 1), (1, None)]
    assert len(graph) == 5 and graph[4].chain == 1 and graph[4].parent == 3
    proposal = json.loads(re.search(r"mu_rho_4 = (\[[^\]]*\])", [l for l in lines if l.startswith("Eq. 3 ")][-1]).group(1))
    kl = [relay.kl_gaussians(task, graph[j].mu, graph[j].sigma, np.array(proposal), task.sigma_node) for j in range(3)]
    assert graph[4].edge_of == int(np.argmin(kl))  # N~ is the nearest node of D in KL
    np.testing.assert_array_equal(graph[4].mu, graph[graph[4].edge_of].mu)  # it starts from N~'s rho
    np.testing.assert_array_equal(graph[0].mu, task.alg2.roots[0][0])
    np.testing.assert_array_equal(graph[3].mu, task.alg2.roots[1][0])
    apart = relay.learn_relay_networks(task, tmp_path / "apart", seed=0, chains=2, merge=False, log=lambda *_: None)
    assert [n.edge_of for n in apart] == [None] * 6 and [n.chain for n in apart] == [0, 0, 0, 1, 1, 1]
    for n, m in zip(graph[:4], apart[:4]):  # the same chains up to the merge
        assert n.v_bar == m.v_bar
    with pytest.raises(relay.RelayError, match="without merging"):
        relay.learn_relay_networks(task, tmp_path / "apart", seed=0, chains=2, resume=True, log=lambda *_: None)
    with pytest.raises(relay.RelayError, match="chain root"):
        relay.learn_relay_networks(task, tmp_path / "x", chains=3, log=lambda *_: None)
    assert chains.main(["cartpole", str(tmp_path / "merge"), "--episodes", "2"]) == 0  # each chain from rho
    rows = json.loads((tmp_path / "merge" / "chains.json").read_text())
    assert [r["chain"] for r in rows] == [0, 1] and rows[1]["merged_into"] == graph[4].edge_of
    assert rows[1]["entries"] == chains.chain_entries(graph, 1) and sum(rows[0]["direction"].values()) == 2


def test_cli_chain_options_are_checked():
    r = run_cli("cartpole", "--no-merge")
    assert r.returncode == 2 and "--no-merge needs --chains" in r.stderr
    r = run_cli("cartpole", "--chains", "0")
    assert r.returncode == 2 and "--chains must be >= 1" in r.stderr


def test_cartpole_side_is_where_the_pole_was_last_caught_from():
    task = relay.cartpole_task()
    def side(thetas):
        s = np.zeros((len(thetas), 4))
        s[:, 1] = thetas
        return chains.cartpole_side(task.obs_of_state(s))
    assert side([math.pi, 2.0, 0.5, 0.0, 0.0]) == "left"  # theta > 0: leaning towards -x
    assert side([math.pi, -2.0, -0.5, 0.0]) == "right"
    assert side([math.pi, 2.0, 0.5, 2.0, math.pi, -2.0, -0.5, 0.0]) == "right"  # over the top once, caught on the right
    assert side([math.pi, 2.0, math.pi]) == "never up"


@pytest.mark.parametrize("name", ["hopper", "walker-push"])
def test_robot_chain_roots_lean_back_then_forward_and_sample_valid_states(name):
    task = relay.TASKS[name]()
    (mu0, sigma0), (mu1, _) = task.alg2.roots
    assert mu0[2] > task.mu_rho0[2] > mu1[2]  # torso pitch: back, then forward
    s = task.sample_states(mu0, sigma0, 16, np.random.default_rng(0))
    assert task.constraint(s).min() > -1e-9


# ------------------------------------------------------------------ what a node keeps, what Alg. 1 reports
def policy_part(agent: Agent) -> dict:
    """pi_k with its normaliser: what the final value regression leaves alone."""
    return {k: v.clone() for k, v in agent.state_dict().items() if not k.startswith("v.")}


def same_tensors(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def kept_child():
    """A root, then a child that is never done (bar 2.0) over 5 updates with checks at updates
    2 (50 %) and 4 (100 %), the hand-over regression on; what the child and its parent were
    at every update (before that update's check: the pair the check runs)."""
    task = small_task(node_eval_every=2, node_steps=128 * 5, node_success=2.0)
    graph = []
    relay.train_node(task, graph, task.mu_rho0, task.sigma_rho0, None, seed=0, log=lambda *_: None)
    v_bar_trained = graph[0].v_bar
    task.success = planned(True, False, True, True)  # the checks' episodes, in order: 50 % at update 2, 100 % at 4
    seen = {}

    def on_update(samples):
        seen[samples // 128] = (policy_part(graph[1].agent), relay.snapshot(graph[0]))
    lines = []
    relay.train_node(task, graph, task.mu_rho, task.sigma_node, 0, seed=1, log=lines.append, on_update=on_update)
    return task, graph, seen, v_bar_trained, lines


def test_a_node_that_is_not_done_ends_on_its_best_checked_policy_not_on_its_last_update(kept_child):
    task, graph, seen, _, lines = kept_child
    child = graph[1]
    assert child.samples == 128 * 5 and not child.done
    assert same_tensors(policy_part(child.agent), seen[4][0])  # update 4's policy, the best check ...
    assert not same_tensors(policy_part(child.agent), seen[5][0])  # ... not update 5's, which no check saw
    assert any("keeping the policy of update 4" in l for l in lines)


def test_the_kept_policy_comes_back_with_the_parent_its_check_ran_against(kept_child):
    task, graph, seen, _, _ = kept_child
    parent_then = seen[4][1]
    assert not same_tensors(seen[2][1][0], parent_then[0])  # V_0 was refitted between the checks ...
    assert same_tensors(graph[0].agent.state_dict(), parent_then[0])  # ... and is back as update 4's check saw it
    assert graph[0].v_bar == parent_then[1]


def test_the_handover_regression_recomputes_v_bar_for_the_refitted_v(kept_child):
    task, graph, seen, v_bar_trained, _ = kept_child
    root = graph[0]
    th = root.alg3
    assert root.v_bar != v_bar_trained  # the refitted V_0 has a threshold of its own ...
    assert root.v_bar == relay.best_split(relay.value(root, th["start_obs"]), th["good"])  # ... Alg. 3's on its labels
    np.testing.assert_array_equal(root.zone, th["starts"][relay.value(root, th["start_obs"]) > root.v_bar])


def test_nr_and_cl_spend_every_sample_auto_spent(tmp_path):
    task = small_task(eval_episodes=2)
    torch.manual_seed(0)
    mus = [task.mu_rho0, np.array([0.0, 1.0, 0.0, 0.0]), np.array([0.0, 2.0, 0.0, 0.0])]
    trained = [relay.Node(mu, task.sigma_node, k - 1 if k else None, Agent(5, 1, (16, 16)), 1.0, samples=s,
                          check=c) for k, (mu, s, c) in enumerate(zip(mus, [128, 256, 128], [0.5, 1.0, 0.0]))]
    auto = tmp_path / "seed0" / "auto"
    relay.save_graph(task, trained, auto, 0)
    (auto / "result.json").write_text(json.dumps({"method": "AUTO", "seed": 0, "nodes": 3, "samples": 512}))
    results = baselines.compare(task, tmp_path, [0], every=10 ** 6, episodes=2, log=lambda *_: None,
                            methods=("AUTO", "ONE", "NR", "CL"), write=False)
    assert {r["method"]: r["samples"] for r in results} == {"AUTO": 512, "ONE": 512, "NR": 512, "CL": 512}
    assert [n.samples for n in relay.load_graph(task, tmp_path / "seed0" / "nr", 0)] == [128, 256, 128]


def test_the_summary_counts_nodes_and_fresh_rollouts():
    s = {"task": "cartpole", "seed": 0, "nodes": 1, "samples": 128, "checks": [0.97],
         "wall_seconds": 1.0, "node_seconds": 1.0, "success_rate": 0.98, "mean_return": 1.0, "eval_episodes": 100,
         "per_node": [], "root_alone": None}
    lines = []
    relay.print_summary(s, lines.append)
    assert any("1 node," in l and "98% over 100 fresh rollouts" in l for l in lines)  # "1 node", not "1 nodes"
    s.update(nodes=2, root_alone={"success_rate": 0.5, "mean_return": 2.0})
    relay.print_summary(s, lines.append)
    assert any("2 nodes," in l for l in lines) and lines[-1].startswith("node 0 alone from the same starts: success 50%")


def test_library_training_runs_torch_on_one_thread_as_the_cli_does(tmp_path):
    task = small_task(max_nodes=1)
    threads = []
    torch.set_num_threads(2)
    try:
        relay.learn_relay_networks(task, tmp_path, seed=0, log=lambda *_: threads.append(torch.get_num_threads()))
        assert threads and set(threads) == {1}
        assert torch.get_num_threads() == 2  # the caller's setting comes back
    finally:
        torch.set_num_threads(1)


# ------------------------------------------------------------------ CLI: bad input is one line, exit 2, nothing lost
TINY_TASK_BASE = '''
from pathlib import Path
import gymnasium as gym
import relay
from ppo import PPOConfig

def tiny(**changes):  # 2 s episodes (the cartpole's are 8 s), tiny budgets
    return relay.configured(relay.cartpole_task(), name="tiny", ppo=PPOConfig(n_envs=2, n_steps=64, epochs=2,
                            minibatch=64, hidden=(16, 16)), root_steps=256, node_steps=256, node_eval_every=2,
                            node_eval_episodes=2, eval_episodes=4, threshold_samples=8, regression_episodes=2,
                            max_nodes=2, make_env=lambda **kw: gym.make("RelayCartpoleSwingUp-v0",
                            disable_env_checker=True, max_episode_steps=100, **kw), **changes)
'''
TINY_TASK = TINY_TASK_BASE + '''
def task():
    t = tiny(success_target=2.0)
    flag, out = Path(__file__).with_suffix(".interrupt"), Path(__file__).parent / "run"
    success = t.success

    def interrupted(obs, failed):  # Ctrl-C at the first episode after `flag` exists and N nodes are saved
        if flag.exists() and len(list(out.glob("node_*.pt"))) >= int(flag.read_text()):
            flag.unlink()
            raise KeyboardInterrupt
        return success(obs, failed)
    t.success = interrupted
    return t
'''


@pytest.fixture
def tiny_task_file(tmp_path):
    path = tmp_path / "tiny.py"
    path.write_text(TINY_TASK)
    return path


def test_cli_trains_a_task_from_a_users_file(tiny_task_file, capsys):
    assert relay.main([str(tiny_task_file), "--out", str(tiny_task_file.parent / "run")]) == 0
    assert "task tiny, seed 0: " in capsys.readouterr().out
    assert relay.main([f"{tiny_task_file}:nothing"]) == 2
    assert "has no Task named 'nothing'" in capsys.readouterr().err


@pytest.mark.parametrize("make, args, message", [
    (lambda d: (d / "README.md").write_text("x"), ["--out", "{d}/README.md"], "is a file, not a run folder"),
    (lambda d: (d / "README.md").write_text("x"), ["--out", "{d}/README.md/sub"], "cannot create the run folder"),
    (lambda d: None, ["--resume", "--out", "{d}/never"], "there is no run folder"),
    (lambda d: (d / "README.md").write_text("x"), ["--evaluate", "{d}/README.md"], "is a file, not a folder"),
    (lambda d: None, ["--evaluate", "{d}/never"], "does not exist"),
])
def test_cli_bad_run_folders_are_one_line_errors(tmp_path, capsys, make, args, message):
    make(tmp_path)
    assert relay.main(["cartpole", *[a.format(d=tmp_path) for a in args]]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_cli_interrupt_prints_the_command_that_resumes_the_folder_it_was_training(tiny_task_file, capsys):
    run = tiny_task_file.parent / "run"
    flag = tiny_task_file.with_suffix(".interrupt")
    flag.write_text("0")  # Ctrl-C while node 0 trains: nothing is saved, and the message says so
    assert relay.main([str(tiny_task_file), "--out", str(run), "--seed", "3"]) == 130
    assert "no node had finished, nothing is saved" in capsys.readouterr().err
    flag.write_text("1")  # Ctrl-C after node 0 is saved
    assert relay.main([str(tiny_task_file), "--out", str(run), "--seed", "3"]) == 130
    err = capsys.readouterr().err
    assert "1 finished node saved" in err
    command = err.split("continue with: python relay.py ")[1].split()
    assert command == [str(tiny_task_file), "--out", str(run), "--seed", "3", "--resume"]
    assert relay.main(command) == 0  # typed as printed, it resumes that folder
    assert "resuming from 1 finished node(s) in " + str(run) in capsys.readouterr().out


def readme_bad_input_rows() -> list[tuple[str, str]]:
    rows = [l.split("|")[1:3] for l in (HERE / "README.md").read_text().splitlines()
            if l.strip().startswith("| `python relay.py ")]
    return [(cmd.strip().strip("`"), msg.strip().strip("`")) for cmd, msg in rows]


def test_the_readmes_bad_input_table_is_what_the_cli_does(monkeypatch, capsys):
    rows = readme_bad_input_rows()
    assert len(rows) >= 10
    monkeypatch.chdir(HERE)
    mains = {"relay.py": relay.main, "experiments/baselines.py": baselines.main, "experiments/render.py": render.main}
    for command, message in rows:
        try:
            code = mains[shlex.split(command)[1]](shlex.split(command)[2:])
        except SystemExit as e:  # argparse's own errors exit from inside main
            code = e.code
        assert code == 2, command
        err = capsys.readouterr().err
        assert err.strip().splitlines() == [err.strip()] and message in err, (command, err)
    assert not (HERE / "runs" / "no-such-run").exists() and (HERE / "README.md").is_file()


def test_the_readme_states_the_node_bars_the_tasks_use():
    text = (HERE / "README.md").read_text()
    bullet = text[text.index("**A node is done**"):].split("\n- ")[0]
    default = relay.Schedule.__dataclass_fields__["node_success"].default
    assert f"default {default}" in bullet and f"cartpole {relay.cartpole_task().schedule.node_success}" in bullet
    assert {relay.TASKS[t]().schedule.node_success for t in ("hopper", "walker", "humanoid")} == {0.8}
    push = relay.TASKS["walker-push"]().schedule
    assert (push.node_success, push.root_steps) == (push.success_target, 1_500_000)
    assert "the robots 0.8" in bullet and "walker-push 0.9" in bullet and "walker-push 1.5M" in bullet


def test_the_readme_counts_the_task_fields_and_names_each_optional_one():
    text = (HERE / "README.md").read_text()
    optional = text[text.index("Optional ("):].split("\n\n")[0]
    assert f"Optional ({len(dataclasses.fields(relay.Task))} fields in all, `relay.Task`)" in optional
    for name in ("constraint", "root_termination", "valid_state", "alpha", "subtasks", "switching", "schedule",
                 "alg2", "measures"):
        assert f"`{name}" in optional and name in relay.Task.__dataclass_fields__


@pytest.mark.parametrize("name", sorted(relay.TASKS))
def test_every_tasks_value_looks_at_least_two_seconds_ahead(name):
    # V_k decides hand-overs (Eq. 4, execution); it sees ~1 / (1 - gamma) steps ahead. A robot that
    # falls 1-4 s after a hand-over looked good to a V with gamma 0.99 (0.8 s at dt 0.008 s)
    task = relay.TASKS[name]()
    env = task.make_env()
    horizon = env.unwrapped.dt / (1.0 - task.ppo.gamma)
    env.close()
    assert horizon >= 2.0 - 1e-9, f"{name}: V's horizon {horizon:.2f} s"


# ------------------------------------------------------------------ seed sweeps (experiments/seeds.py): real subprocesses
SEEDS = HERE / "experiments" / "seeds.py"
TINY_SWEEP_TASK = TINY_TASK_BASE + "\ndef task():\n    return tiny()\n"
KEYS = ("samples", "success_rate", "mean_return", "nodes")


def default_sigint():  # a shell's background job inherits SIGINT ignored; Ctrl-C needs Python's handler
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def run_seeds(*args, cwd=HERE, **popen):
    cmd = [sys.executable, str(SEEDS), *map(str, args)]
    if popen:
        return subprocess.Popen(cmd, cwd=cwd, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, **popen)
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=600)


def summary(folder: Path) -> dict:
    return json.loads((folder / "summary.json").read_text())


def stamps(folder: Path) -> dict:
    """Every file under folder with its mtime and size: what training would change."""
    return {str(f.relative_to(folder)): (f.stat().st_mtime_ns, f.stat().st_size) for f in folder.rglob("*")
            if f.is_file()}


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    """One sweep of seeds 0,1 with --workers 2, and the single run of seed 0 a user would type
    (both at once: they are independent processes)."""
    d = tmp_path_factory.mktemp("sweep")
    (d / "tiny.py").write_text(TINY_SWEEP_TASK)
    single = subprocess.Popen([sys.executable, str(HERE / "relay.py"), "tiny.py", "--seed", "0", "--out", "other"],
                              cwd=d, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    r = run_seeds(d / "tiny.py", "--seeds", "0,1", "--workers", "2", "--out", d / "sweep")
    _, err = single.communicate(timeout=600)
    assert single.returncode == 0, err
    assert r.returncode == 0, r.stdout + r.stderr
    return d, r


@pytest.mark.xdist_group("swept")  # one module fixture, built once on one worker
def test_workers_sweep_equals_single_runs(swept):
    d, r = swept
    out = d / "sweep"
    for name in ("seed0", "seed1", "seed0.log", "seed1.log", "seeds.csv", "seeds.md", "seeds.png"):
        assert (out / name).exists(), name
    single, s0 = summary(d / "other"), summary(out / "seed0")
    assert {k: s0[k] for k in KEYS} == {k: single[k] for k in KEYS}
    assert s0["seed"] == 0 and summary(out / "seed1")["seed"] == 1
    assert (out / "seed1.log").read_text().splitlines()[0].endswith(f"--seed 1 --out {out / 'seed1'}")
    first = (out / "seed0.log").read_text().splitlines()[0]  # the logged command is the user's command
    assert first.endswith(f"relay.py {d / 'tiny.py'} --seed 0 --out {out / 'seed0'}")
    rows = list(csv.DictReader(open(out / "seeds.csv")))
    assert [int(x["seed"]) for x in rows] == [0, 1]
    for row in rows:
        s = summary(out / f"seed{row['seed']}")
        assert (int(row["samples"]), float(row["success"]), float(row["mean_return"]), int(row["nodes"])) == \
               (s["samples"], s["success_rate"], s["mean_return"], s["nodes"])
        assert row["wall_from"] == "wall_seconds" and float(row["wall_s"]) == s["wall_seconds"]
    assert "seed 0 finished:" in r.stdout and "(2 of 2 done)" in r.stdout
    md = (out / "seeds.md").read_text()
    assert md in r.stdout  # the printed table is the file
    assert "task tiny: 2 seed(s) run" in md and "success target 95%" in md


@pytest.mark.xdist_group("swept")  # one module fixture, built once on one worker
def test_resume_skips_finished_and_resumes_interrupted(swept, tmp_path):
    d, _ = swept
    out = tmp_path / "sweep"
    shutil.copytree(d / "sweep", out)
    before = stamps(out / "seed0")
    log0 = (out / "seed0.log").read_text()
    # seed 1 as if interrupted while training its last node: no summary, the graph one node short
    (out / "seed1" / "summary.json").unlink()
    g = json.loads((out / "seed1" / "graph.json").read_text())
    g["nodes"] = g["nodes"][:-1]
    (out / "seed1" / "graph.json").write_text(json.dumps(g))
    r = run_seeds(d / "tiny.py", "--seeds", "0,1", "--workers", "2", "--out", out)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "1 finished earlier (skipped), 1 to resume, 0 to run" in r.stdout
    assert stamps(out / "seed0") == before and (out / "seed0.log").read_text() == log0  # not retrained
    log1 = (out / "seed1.log").read_text()
    assert f"--out {out / 'seed1'} --resume\n" in log1
    assert f"resuming from {len(g['nodes'])} finished node(s)" in log1
    s1, whole = summary(out / "seed1"), summary(d / "sweep" / "seed1")
    assert s1["wall_seconds"] is None
    assert {k: s1[k] for k in KEYS} == {k: whole[k] for k in KEYS}  # every node has its own seed (relay.node_seed)
    row = {x["seed"]: x for x in csv.DictReader(open(out / "seeds.csv"))}["1"]
    assert row["wall_from"] == "node_seconds" and float(row["wall_s"]) == s1["node_seconds"]


@pytest.mark.xdist_group("swept")  # one module fixture, built once on one worker
def test_failed_seeds_are_reported_and_the_sweep_goes_on(swept, tmp_path):
    d, _ = swept
    out = tmp_path / "sweep"
    shutil.copytree(d / "sweep", out)
    shutil.copytree(out / "seed1", out / "seed2")
    for s in (1, 2):  # interrupted runs whose graph.json is broken: relay.py --resume exits 2
        (out / f"seed{s}" / "summary.json").unlink()
        (out / f"seed{s}" / "graph.json").write_text("{")
    r = run_seeds(d / "tiny.py", "--seeds", "0-2", "--workers", "1", "--out", out)
    assert r.returncode == 1, r.stdout + r.stderr
    for s in (1, 2):
        assert f"seed {s} FAILED (exit 2): relay.py: error: {out / f'seed{s}' / 'graph.json'}: corrupt graph file" \
               in r.stdout
    assert "2 seed(s) failed: 1, 2" in r.stderr
    md = (out / "seeds.md").read_text()
    assert [ln.split("|")[1].strip() for ln in md.splitlines()[2:] if ln.startswith("|")] == ["0"]
    assert "no result for seed(s) 1, 2" in md


@pytest.mark.xdist_group("swept")  # one module fixture, built once on one worker
def test_ctrl_c_stops_the_children(swept, tmp_path):
    d, _ = swept
    out = tmp_path / "sweep"
    p = run_seeds(d / "tiny.py", "--seeds", "0-3", "--workers", "2", "--out", out, preexec_fn=default_sigint)
    deadline = time.time() + 120
    while not ((out / "seed0.log").exists() and (out / "seed0.log").stat().st_size) and time.time() < deadline:
        time.sleep(0.1)
    time.sleep(1)  # the children are importing (seconds): far from a result
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 130, stdout + stderr
    assert len(stderr.strip().splitlines()) == 1 and "run the same command" in stderr
    assert not any((out / f"seed{s}" / "summary.json").exists() for s in range(4))
    assert not (out / "seed2.log").exists()  # no new job started after Ctrl-C
    assert (out / "seed0.log").read_text().rstrip().endswith("[relay.py ended by signal SIGTERM]")
    alive = []
    for c in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            alive += [c] if str(out).encode() in c.read_bytes() else []
        except OSError:
            pass
    assert not alive


@pytest.mark.parametrize("args", [["--seeds", "x"], ["--seeds", "5-2"], ["--seeds", "1-"], ["nosuch", "--seeds", "0"],
                                  ["--seeds", "0", "--", "--seed", "3"], ["--workers", "0", "--seeds", "0"]])
def test_bad_input_one_line_exit_2(args, tmp_path):
    r = run_seeds(*([] if args[0] == "nosuch" else ["cartpole"]), "--out", tmp_path / "x", *args)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and r.stderr.startswith("seeds.py: error:"), r.stderr
    assert not (tmp_path / "x").exists()


def test_ray_missing_is_one_line(tmp_path):
    code = ("import runpy, sys; sys.modules['ray'] = None; "  # as if ray were not installed
            f"sys.argv = ['seeds.py', 'cartpole', '--seeds', '0', '--ray', '--out', {str(tmp_path / 'x')!r}]; "
            f"runpy.run_path({str(SEEDS)!r}, run_name='__main__')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=HERE, timeout=120)
    assert r.returncode == 2 and r.stderr.strip() == 'seeds.py: error: --ray needs ray: pip install -e ".[cluster]"'


@pytest.mark.xdist_group("swept")  # one module fixture, built once on one worker
def test_ray_equals_workers(swept, tmp_path):
    pytest.importorskip("ray")
    d, _ = swept
    r = run_seeds(d / "tiny.py", "--seeds", "0,1", "--ray", "--workers", "2", "--out", tmp_path / "ray")
    assert r.returncode == 0, r.stdout + r.stderr
    for s in (0, 1):
        a, b = summary(tmp_path / "ray" / f"seed{s}"), summary(d / "sweep" / f"seed{s}")
        assert {k: a[k] for k in KEYS} == {k: b[k] for k in KEYS}
    assert (tmp_path / "ray" / "seeds.csv").exists() and "seed 1 finished:" in r.stdout


def test_baselines_run_their_seeds_as_parallel_jobs_with_the_numbers_of_one_after_another(tmp_path):
    file = tmp_path / "tiny_cmp.py"
    file.write_text(TINY_TASK_BASE + "\ndef task():\n    t = tiny(success_target=2.0)\n    return t\n")
    opts = ["--seeds", "2", "--methods", "AUTO,ONE", "--every", "128", "--episodes", "3"]
    assert baselines.main(["compare", str(file), *opts, "--out", str(tmp_path / "serial")]) == 0
    r = subprocess.run([sys.executable, str(HERE / "experiments" / "baselines.py"), "compare", str(file), *opts,
                        "--out", str(tmp_path / "jobs"), "--workers", "2"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    for s in (0, 1):  # each seed was its own job: the same command for that seed alone
        assert (tmp_path / "jobs" / f"seed{s}.log").read_text().splitlines()[0].endswith(
            f"--seeds 1 --first-seed {s} --out {tmp_path / 'jobs'}")
        for m in ("auto", "one"):
            a, b = (json.loads((tmp_path / d / f"seed{s}" / m / "result.json").read_text()) for d in ("serial", "jobs"))
            assert {k: v for k, v in a.items() if k != "seconds"} == {k: v for k, v in b.items() if k != "seconds"}
    assert [l for l in (tmp_path / "jobs" / "curves.csv").read_text().splitlines()] == \
        (tmp_path / "serial" / "curves.csv").read_text().splitlines()  # then tabulated as one command


@pytest.mark.xdist_group("swept")  # one module fixture, built once on one worker
def test_table_only_trains_nothing(swept, tmp_path):
    d, _ = swept
    out = tmp_path / "sweep"
    shutil.copytree(d / "sweep", out)
    for ext in ("csv", "md", "png"):
        (out / f"seeds.{ext}").unlink()
    before = {s: stamps(out / f"seed{s}") for s in (0, 1)}
    logs = {s: (out / f"seed{s}.log").read_text() for s in (0, 1)}
    r = run_seeds(d / "tiny.py", "--table-only", "--out", out, "--table", tmp_path / "docs" / "tiny_seeds")
    assert r.returncode == 0, r.stdout + r.stderr
    assert {s: stamps(out / f"seed{s}") for s in (0, 1)} == before
    assert {s: (out / f"seed{s}.log").read_text() for s in (0, 1)} == logs
    for ext in ("csv", "md"):  # the tables are a function of the summaries
        assert (out / f"seeds.{ext}").read_text() == (d / "sweep" / f"seeds.{ext}").read_text()
        assert (tmp_path / "docs" / f"tiny_seeds.{ext}").read_text() == (out / f"seeds.{ext}").read_text()
    assert (out / "seeds.png").exists() and (tmp_path / "docs" / "tiny_seeds.png").exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    r = run_seeds(d / "tiny.py", "--table-only", "--out", empty)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def test_relay_runs_blas_on_one_thread_unless_the_user_says_otherwise():
    # SLSQP's Eq. 3 answer differs in its last bits with BLAS's thread count, and then a seed
    # trains another graph: relay sets one thread before numpy loads BLAS, as a default
    code = "import os, relay; print(os.environ['OPENBLAS_NUM_THREADS'], os.environ['OMP_NUM_THREADS'])"
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=HERE, env=env).stdout
    assert out.split() == ["1", "1"]
    env["OMP_NUM_THREADS"] = "2"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=HERE, env=env).stdout
    assert out.split() == ["1", "2"]
