"""A Task for gymnasium's Pendulum-v1, an env this project did not write: python relay.py experiments/pendulum_task.py"""
import math

import gymnasium as gym
import numpy as np

import relay


def make_env(**kw):  # Eq. 4's bonus alpha * V must be a reward: Pendulum's r in [-16.3, 0] becomes [0, 1]
    return gym.wrappers.TransformReward(gym.make("Pendulum-v1", **kw), lambda r: 1.0 + r / 16.2736044)


def reset_to(env, state, seed=None):  # install a state drawn from rho_k; Pendulum's state is [theta, theta_dot]
    env.reset(seed=seed)
    env.unwrapped.state = np.array(state, dtype=np.float64)
    return np.array([math.cos(state[0]), math.sin(state[0]), state[1]], np.float32)


task = relay.Task(
    name="pendulum", make_env=make_env, reset_to=reset_to,
    # the observation of a state, in numpy (xp=np) and differentiably in torch (xp=torch), for Eq. 3
    obs_of_state=lambda s, xp=np: xp.stack([xp.cos(s[..., 0]), xp.sin(s[..., 0]), s[..., 1]], -1),
    mu_rho=np.array([math.pi, 0.0]), sigma_rho=np.array([0.1, 0.1]),    # the original task: hanging
    mu_rho0=np.zeros(2), sigma_rho0=np.array([0.3, 0.5]),               # the root's easy version: near upright
    sigma_node=np.array([0.8, 1.5]),                                    # spread of every later rho_k (as cartpole's pole)
    state_low=np.array([-4.0, -8.0]), state_high=np.array([4.0, 8.0]),  # box for Eq. 3 and for sampled starts
    angles=(0,),                                                        # theta = pi and -pi are one state
    success=lambda obs, failed: bool(np.all(obs[-20:, 0] > 0.95)),      # upright for the last 20 steps
    schedule=relay.Schedule(root_steps=100_000, node_steps=200_000))    # PPO samples: the root, each later node
