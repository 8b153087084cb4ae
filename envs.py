"""Environments for relay networks, simulated with pymunk, as gymnasium environments.

This file knows nothing about learning: each environment is a plain `gymnasium.Env`
that can also (a) install an arbitrary physical state at reset, `reset(options={"state": s})`,
and read it back through the `state` property, because the relay algorithm's initial
state distributions rho_k are Gaussians over states, and (b) map a state to its
observation and to its environment constraints C(s) >= 0 (paper Eq. 3) with functions
that work on numpy arrays and, unchanged, on torch tensors (pass `xp=torch`), so the
relay optimiser can differentiate through them.

Tasks follow Appendix B of Kumar, Ha, Liu, "Expanding Motor Skills using Relay
Networks" (CoRL 2018); model numbers are from ../shared/REFERENCE.md.
"""
from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import pymunk
from gymnasium import spaces


def wrap_angle(theta):
    """Wrap an angle to [-pi, pi): 0 stays 0 (upright), pi and -pi both mean hanging."""
    return (theta + math.pi) % (2 * math.pi) - math.pi


class CartpoleSwingUp(gym.Env):
    """
    ## Description
    A pole hinged on a cart that moves along a 4 m track (paper Appendix B.1). The goal is
    to swing the pole up from hanging and balance it upright while keeping the cart near
    the middle, pushing the cart only horizontally. Simulated with pymunk: the cart slides
    on a groove joint, the pole is a uniform rod on a pivot joint, 10 physics steps of 2 ms
    per 0.02 s control step.

    ## Action Space
    `Box(-1, 1, (1,), float32)`; actions outside are clipped.

    | Num | Action                         | Min | Max | Unit          |
    |-----|--------------------------------|-----|-----|---------------|
    | 0   | horizontal force on the cart   | -1  | 1   | x 100 N       |

    ## Observation Space
    `Box((5,), float32)`. The pole angle is observed as (cos theta, sin theta): the policy and
    value networks then see one smooth point for "hanging" (theta = pi and theta = -pi are
    the same pose) and "upright" is simply cos theta = 1.

    | Num | Observation            | Min  | Max | Unit  |
    |-----|------------------------|------|-----|-------|
    | 0   | cart position x        | -Inf | Inf | m     |
    | 1   | cos theta              | -1   | 1   |       |
    | 2   | sin theta              | -1   | 1   |       |
    | 3   | cart velocity          | -Inf | Inf | m/s   |
    | 4   | pole angular velocity  | -Inf | Inf | rad/s |

    ## State
    `state = [x, theta, x_dot, theta_dot]`, theta = 0 upright, counter-clockwise positive
    (theta > 0 leans the pole towards -x), wrapped to [-pi, pi) when read.

    ## Rewards
    `r = cos(theta) - x**2 - 0.01 * a**2 + 2` per step, a the action in [-1, 1] (the force in
    units of the 100 N limit; in newtons the control cost would swamp everything else).

    ## Starting State
    Hanging still in the middle of the track, each state entry plus uniform noise in
    [-0.05, 0.05]; or exactly `options["state"]` when given.

    ## Episode End
    Terminated when the cart leaves the track (|x| > 2 m). Truncated at 400 steps (8 s)
    by the registered time limit.

    ## Arguments
    `gymnasium.make("RelayCartpoleSwingUp-v0", render_mode=None | "rgb_array" | "human")`.

    ## Version History
    v0: first version.
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 50}

    force_limit = 100.0  # N
    cart_mass = 5.42  # kg
    pole_mass = 0.595  # kg
    pole_length = 1.0  # m, uniform rod hinged at one end
    track_half = 2.0  # m
    dt = 0.02  # s per action
    substeps = 10  # pymunk steps per action

    def __init__(self, render_mode: str | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        high = np.array([np.inf, 1, 1, np.inf, np.inf], np.float32)
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self._build()
        self._screen = None
        self._clock = None

    def _build(self):
        self.space = pymunk.Space()
        self.space.gravity = (0.0, -9.81)
        L, m = self.pole_length, self.pole_mass
        self.cart = pymunk.Body(self.cart_mass, float("inf"))  # infinite moment: the cart never tilts
        self.pole = pymunk.Body(m, m * L * L / 12.0)
        groove = pymunk.GrooveJoint(self.space.static_body, self.cart, (-100, 0), (100, 0), (0, 0))
        pivot = pymunk.PivotJoint(self.cart, self.pole, (0, 0), (0, -L / 2))
        for joint in (groove, pivot):
            joint.error_bias = 1e-30  # correct joint drift fully every step (default: ~1 %)
        self.space.add(self.cart, self.pole, groove, pivot)
        self._set_state(np.array([0.0, math.pi, 0.0, 0.0]))

    # --- state <-> physics ---------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        """The full physical state [x, theta, x_dot, theta_dot] (float64)."""
        return np.array([self.cart.position.x, wrap_angle(self.pole.angle),
                         self.cart.velocity.x, self.pole.angular_velocity])

    def _set_state(self, s):
        x, theta, x_dot, theta_dot = (float(v) for v in s)
        half = self.pole_length / 2
        r = (-half * math.sin(theta), half * math.cos(theta))  # pivot -> pole centre of mass
        self.cart.position, self.cart.velocity = (x, 0.0), (x_dot, 0.0)
        self.pole.angle, self.pole.angular_velocity = theta, theta_dot
        self.pole.position = (x + r[0], r[1])
        self.pole.velocity = (x_dot - theta_dot * r[1], theta_dot * r[0])  # v_cart + omega x r
        self.space.reindex_shapes_for_body(self.pole)

    @staticmethod
    def observation_of_state(state, xp=np):
        """Observation [x, cos th, sin th, x_dot, th_dot] of states `(..., 4)`; numpy or torch."""
        x, th, xd, thd = state[..., 0], state[..., 1], state[..., 2], state[..., 3]
        return xp.stack([x, xp.cos(th), xp.sin(th), xd, thd], -1)

    @classmethod
    def constraint(cls, state, xp=np):
        """Environment constraints C(s) >= 0 of Eq. 3, `(..., 1)`: the cart is on the track.

        Written as track_half**2 - x**2 so that it is smooth for SLSQP."""
        return (cls.track_half ** 2 - state[..., 0] ** 2)[..., None]

    # --- gymnasium API ---------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if options and "state" in options:
            s = np.asarray(options["state"], dtype=np.float64)
            if s.shape != (4,) or not np.all(np.isfinite(s)):
                raise ValueError(f"options['state'] must be 4 finite numbers [x, theta, x_dot, theta_dot], got {s!r}")
        else:
            s = np.array([0.0, math.pi, 0.0, 0.0]) + self.np_random.uniform(-0.05, 0.05, 4)
        self._set_state(s)
        if self.render_mode == "human":
            self.render()
        return self._obs(), {}

    def _obs(self):
        # same as observation_of_state(self.state), without the array round trip (hot path)
        th = self.pole.angle
        return np.array([self.cart.position.x, math.cos(th), math.sin(th),
                         self.cart.velocity.x, self.pole.angular_velocity], np.float32)

    def step(self, action):
        a = min(max(float(np.asarray(action).flat[0]), -1.0), 1.0)
        h, force, cart, space = self.dt / self.substeps, (a * self.force_limit, 0.0), self.cart, self.space
        for _ in range(self.substeps):
            cart.force = force  # pymunk zeroes forces after each step
            space.step(h)
        x, theta = self.cart.position.x, self.pole.angle
        reward = math.cos(theta) - x * x - 0.01 * a * a + 2.0
        terminated = abs(x) > self.track_half
        if self.render_mode == "human":
            self.render()
        return self._obs(), reward, terminated, False, {}

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode; pass render_mode='rgb_array'")
            return None
        try:
            import pygame
        except ImportError as e:
            raise gym.error.DependencyNotInstalled('pygame is needed to render: pip install -e ".[render]"') from e
        W, H, scale = 600, 300, 120.0  # pixels; pixels per metre
        if self._screen is None:
            pygame.init()
            if self.render_mode == "human":
                pygame.display.init()
                self._screen = pygame.display.set_mode((W, H))
            else:
                self._screen = pygame.Surface((W, H))
            self._clock = pygame.time.Clock()
        surf = pygame.Surface((W, H))
        surf.fill((255, 255, 255))
        ground = H * 0.6

        def px(p):
            return int(W / 2 + p[0] * scale), int(ground - p[1] * scale)

        pygame.draw.line(surf, (0, 0, 0), px((-self.track_half, 0)), px((self.track_half, 0)), 2)
        cx, _ = self.cart.position
        pygame.draw.rect(surf, (40, 40, 40), pygame.Rect(px((cx - 0.25, 0.12)), (int(0.5 * scale), int(0.24 * scale))))
        th = self.pole.angle
        tip = (cx - self.pole_length * math.sin(th), self.pole_length * math.cos(th))
        pygame.draw.line(surf, (202, 152, 101), px((cx, 0)), px(tip), 8)
        pygame.draw.circle(surf, (129, 132, 203), px((cx, 0)), 5)
        self._screen.blit(surf, (0, 0))
        if self.render_mode == "human":
            pygame.event.pump()
            self._clock.tick(self.metadata["render_fps"])
            pygame.display.flip()
            return None
        return np.transpose(np.array(pygame.surfarray.pixels3d(self._screen)), (1, 0, 2)).copy()

    def close(self):
        if self._screen is not None:
            import pygame
            if self.render_mode == "human":
                pygame.display.quit()
            pygame.quit()
            self._screen = None


gym.register(id="RelayCartpoleSwingUp-v0", entry_point=f"{__name__}:CartpoleSwingUp", max_episode_steps=400)
