"""Environments for relay networks, simulated with pymunk, as gymnasium environments.

This file knows nothing about learning: each environment is a plain `gymnasium.Env`
that can also (a) install an arbitrary physical state at reset, `reset(options={"state": s})`,
and read it back through the `state` property, because the relay algorithm's initial
state distributions rho_k are Gaussians over states, and (b) map a state to its
observation and to its environment constraints C(s) >= 0 (paper Eq. 3) with functions
that work on numpy arrays and, unchanged, on torch tensors (pass `xp=torch`), so the
relay optimiser can differentiate through them.

Tasks follow Appendix B of Kumar, Ha, Liu, "Expanding Motor Skills using Relay
Networks" (CoRL 2018). The robots' models (link lengths, masses, joint limits, torque scales,
0.002 s physics steps, 4 per action) follow OpenAI Gym's Hopper and Walker2d (gym/envs/mujoco/
assets/hopper.xml, walker2d.xml), which Appendix B names as the paper's models.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import pymunk
from gymnasium import spaces


def wrap_angle(theta):
    """Wrap an angle to [-pi, pi): 0 stays 0 (upright), pi and -pi both mean hanging."""
    return (theta + math.pi) % (2 * math.pi) - math.pi


class PygameView:
    """Lazy pygame drawing shared by the environments: `_canvas` gives a blank surface,
    `_present` shows it (human) or returns it as an (H, W, 3) uint8 array (rgb_array)."""

    _screen = None
    _clock = None

    def _canvas(self, W: int, H: int):
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode; pass render_mode='rgb_array'")
            return None, None
        try:
            import pygame
        except ImportError as e:
            raise gym.error.DependencyNotInstalled('pygame is needed to render: pip install -e ".[render]"') from e
        if self._screen is None:
            if self.render_mode == "human":  # only a window needs pygame initialised (no audio, no ALSA noise)
                pygame.display.init()
                self._screen = pygame.display.set_mode((W, H))
                self._clock = pygame.time.Clock()
            else:
                self._screen = pygame.Surface((W, H))
        surf = pygame.Surface((W, H))
        surf.fill((255, 255, 255))
        return pygame, surf

    def _present(self, pygame, surf):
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
            self._screen = None


class CartpoleSwingUp(PygameView, gym.Env):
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
    obs_names = ["x [m]", "cos th", "sin th", "x' [m/s]", "th' [rad/s]"]  # axis labels, for plots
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
        W, H, scale = 600, 300, 120.0  # pixels; pixels per metre
        pygame, surf = self._canvas(W, H)
        if surf is None:
            return None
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
        return self._present(pygame, surf)


# ---------------------------------------------------------------------------------------------
# Planar robots: a torso with a tree of capsule links on hinges, as data (Link), one builder
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Link:
    """One capsule of a planar robot, described in the standing pose (world metres).

    a, b: the capsule's end points; radius; mass (kg); parent: index of the parent link
    (-1 for the torso); anchor: the hinge to the parent; limits (rad, counter-clockwise
    child-minus-parent angle); gear: N m of torque at action 1.
    """
    name: str
    a: tuple
    b: tuple
    radius: float
    mass: float
    parent: int = -1
    anchor: tuple = (0.0, 0.0)
    limits: tuple = (0.0, 0.0)
    gear: float = 0.0


def up_stretches(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The stretches [start, end) of a (T,) bool array where it holds: (starts, ends)."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], up.astype(int), [0]])))
    return edges[::2], edges[1::2]


class PlanarRobot(PygameView, gym.Env):
    """Base of the pymunk hopper (and later walkers): everything but the link table.

    State s = [x, y, theta, q_1..q_J, x_dot, y_dot, theta_dot, q_dot_1..q_dot_J]: the torso's
    centre, its angle and the hinge angles, all angles counter-clockwise positive (pymunk's
    convention; Gym's MuJoCo hopper measures them clockwise, so ours are the negatives of
    Gym's). The observation is the state without x (paper Appendix B.2).
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 125}
    links: tuple = ()
    dt = 0.008  # s per action: 4 physics steps of 2 ms (Gym's Hopper: frame_skip 4, timestep 0.002)
    substeps = 8  # pymunk steps of 1 ms per action: 2 per 2 ms physics step
    joint_damping = 1.0  # N m s / rad, as MuJoCo's hopper file
    alive_bonus = 1.0  # kappa
    root_height = (0.7, 1.8)  # root-node termination bounds of the torso height (m) ...
    root_angle = 0.8  # ... and of |theta| (rad)
    push_speed: float | None = None  # if set, a "pushed" start: standing, moving at this x_dot (m/s)

    def __init__(self, render_mode: str | None = None, root_termination: bool = False,
                 fall_termination: bool = False):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode, self.root_termination = render_mode, root_termination
        self.fall_termination, self._was_up = fall_termination, False
        self.n_joints = len(self.links) - 1
        act = np.ones(self.n_joints, np.float32)
        self.action_space = spaces.Box(-act, act, dtype=np.float32)
        obs_dim = 2 * (3 + self.n_joints) - 1
        self.observation_space = spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.gears = np.array([l.gear for l in self.links[1:]])
        self._build()

    # --- the pymunk model ----------------------------------------------------------------------
    def _build(self):
        self.space = pymunk.Space()
        self.space.gravity = (0.0, -9.81)
        self.space.collision_slop = 0.002  # pymunk's default 0.1 (Space.collision_slop) is 10 cm here: bodies sink
        ground = pymunk.Segment(self.space.static_body, (-1e4, 0.0), (1e4, 0.0), 0.0)
        ground.friction = 0.9
        self.space.add(ground)
        self.bodies, self.joints = [], []
        group = pymunk.ShapeFilter(group=1)  # a robot's own links do not collide
        for link in self.links:
            centre = ((link.a[0] + link.b[0]) / 2, (link.a[1] + link.b[1]) / 2)
            a = (link.a[0] - centre[0], link.a[1] - centre[1])
            b = (link.b[0] - centre[0], link.b[1] - centre[1])
            body = pymunk.Body(link.mass, pymunk.moment_for_segment(link.mass, a, b, link.radius))
            body.position = centre
            shape = pymunk.Segment(body, a, b, link.radius)
            shape.friction, shape.filter = 0.9, group
            self.space.add(body, shape)
            self.bodies.append(body)
        for j, link in enumerate(self.links[1:], start=1):
            parent, child = self.bodies[link.parent], self.bodies[j]
            pivot = pymunk.PivotJoint(parent, child, link.anchor)
            limit = pymunk.RotaryLimitJoint(parent, child, *link.limits)  # limits child.angle - parent.angle
            for c in (pivot, limit):
                c.error_bias = 1e-30  # correct joint drift fully each step (default ~1 %)
            self.space.add(pivot, limit)
            self.joints.append(pivot)
        self.hinges = [(l.parent, j) for j, l in enumerate(self.links) if j]  # (parent, child) body indices

    @property
    def state(self) -> np.ndarray:
        torso = self.bodies[0]
        angle, omega = [b.angle for b in self.bodies], [b.angular_velocity for b in self.bodies]
        q = [angle[c] - angle[p] for p, c in self.hinges]
        qd = [omega[c] - omega[p] for p, c in self.hinges]
        (x, y), (vx, vy) = torso.position, torso.velocity
        return np.array([x, y, angle[0], *q, vx, vy, omega[0], *qd])

    @classmethod
    def _poses(cls, state, xp=np):
        """Forward kinematics: per link (centre x, centre y, angle, omega, v_x, v_y) from a state.

        Works on numpy arrays and torch tensors (..., state_dim); the velocities are those of
        the link's centre of mass."""
        n = len(cls.links) - 1
        x, y, th = state[..., 0], state[..., 1], state[..., 2]
        q, vx, vy, om, qd = (state[..., 3:3 + n], state[..., 3 + n], state[..., 4 + n], state[..., 5 + n],
                             state[..., 6 + n:])
        centre0 = [((l.a[0] + l.b[0]) / 2, (l.a[1] + l.b[1]) / 2) for l in cls.links]
        poses = [(x, y, th, om, vx, vy)]
        for j, l in enumerate(cls.links[1:], start=1):
            px, py, pth, pom, pvx, pvy = poses[l.parent]
            pc = centre0[l.parent]
            rx, ry = l.anchor[0] - pc[0], l.anchor[1] - pc[1]  # parent centre -> hinge, standing pose
            ax = px + xp.cos(pth) * rx - xp.sin(pth) * ry
            ay = py + xp.sin(pth) * rx + xp.cos(pth) * ry
            avx, avy = pvx - pom * (ay - py), pvy + pom * (ax - px)  # v + omega x r
            th_j, om_j = pth + q[..., j - 1], pom + qd[..., j - 1]
            cx, cy = centre0[j][0] - l.anchor[0], centre0[j][1] - l.anchor[1]  # hinge -> child centre
            bx = ax + xp.cos(th_j) * cx - xp.sin(th_j) * cy
            by = ay + xp.sin(th_j) * cx + xp.cos(th_j) * cy
            poses.append((bx, by, th_j, om_j, avx - om_j * (by - ay), avy + om_j * (bx - ax)))
        return poses

    def _set_state(self, s):
        for body, (cx, cy, th, om, vx, vy) in zip(self.bodies, self._poses(np.asarray(s, float))):
            body.position, body.angle = (float(cx), float(cy)), float(th)
            body.velocity, body.angular_velocity = (float(vx), float(vy)), float(om)
            self.space.reindex_shapes_for_body(body)

    @classmethod
    def observation_of_state(cls, state, xp=np):
        """The observation (the state without x), numpy or torch."""
        return state[..., 1:]

    @classmethod
    def constraint(cls, state, xp=np):
        """C(s) >= 0 of Eq. 3, (..., 2 * links + 2 * joints): every capsule end at or above the
        ground (height minus radius) and every hinge inside its limits. Smooth in s."""
        out = []
        for l, (cx, cy, th, *_ ) in zip(cls.links, cls._poses(state, xp)):
            hx, hy = (l.b[0] - l.a[0]) / 2, (l.b[1] - l.a[1]) / 2  # centre -> end b, standing pose
            dy = xp.sin(th) * hx + xp.cos(th) * hy
            out += [cy + dy - l.radius, cy - dy - l.radius]
        for j, l in enumerate(cls.links[1:]):
            out += [state[..., 3 + j] - l.limits[0], l.limits[1] - state[..., 3 + j]]
        return xp.stack(out, -1)

    @classmethod
    def resting_constraint(cls, state, xp=np, within: float = 0.05, tau: float = 0.01):
        """C(s) plus "the body rests on the ground": the lowest capsule end (a smooth minimum,
        -tau log sum exp(-c / tau), which is at most tau log(2 links) below the true one) is no
        more than `within` m above the ground. Eq. 3 with this keeps states physically valid
        and grounded (a hovering body would just fall). (..., 2 * links + 2 * joints + 1)."""
        c = cls.constraint(state, xp)
        ends = c[..., :2 * len(cls.links)]
        m = xp.amin(ends, -1)[..., None]  # shift for a stable log-sum-exp (numpy and torch alike)
        lowest = m[..., 0] - tau * xp.log(xp.sum(xp.exp(-(ends - m) / tau), -1))
        return xp.concatenate([c, (within - lowest)[..., None]], -1)

    @classmethod
    def valid_state(cls, state):
        """The nearest state that satisfies C(s) >= 0 and rests on the ground, changing only
        the hinge angles (clipped into their limits) and the height (the lowest capsule end
        put on the ground). States (..., state_dim), numpy; a copy."""
        s = np.array(state, dtype=np.float64, copy=True)
        n = len(cls.links) - 1
        lo, hi = np.array([l.limits for l in cls.links[1:]]).T
        s[..., 3:3 + n] = np.clip(s[..., 3:3 + n], lo, hi)
        s[..., 1] -= cls.constraint(s)[..., :2 * len(cls.links)].min(-1)
        return s

    # --- gymnasium API -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        if "state" in options:
            s = np.asarray(options["state"], dtype=np.float64)
            if s.shape != (len(self.state),) or not np.all(np.isfinite(s)):
                raise ValueError(f"options['state'] must be {len(self.state)} finite numbers, got {s!r}")
        else:
            name = options.get("start", "standing")
            starts = self.named_starts()
            if name not in starts:
                raise ValueError(f"options['start'] must be one of {sorted(starts)}, got {name!r}")
            s = starts[name] + self.np_random.uniform(-0.005, 0.005, len(self.state))  # Gym's reset noise
        self._build()  # a fresh space: no contact or solver state survives an episode
        self._set_state(s)
        self._was_up = bool(self.up(self._obs()[None])[0])
        return self._obs(), {}

    def _obs(self):
        return self.state[1:].astype(np.float32)

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(self.n_joints), -1.0, 1.0)
        bodies, d = self.bodies, self.joint_damping
        x_before = bodies[0].position.x
        h = self.dt / self.substeps
        tau_a = (self.gears * a).tolist()  # motor torques; plain floats: pymunk's attributes are slow to touch
        for _ in range(self.substeps):  # pymunk zeroes torques after every step: set them each time
            omega = [b.angular_velocity for b in bodies]
            torque = [0.0] * len(bodies)
            for (p, c), ta in zip(self.hinges, tau_a):
                tau = ta - d * (omega[c] - omega[p])  # motor minus joint damping
                torque[c] += tau  # +tau on the child, -tau on the parent
                torque[p] -= tau
            for b, t in zip(bodies, torque):
                b.torque = t
            self.space.step(h)
        s = self.state
        theta = s[2]
        x_dot = (s[0] - x_before) / self.dt
        reward = x_dot - 1e-3 * float(a @ a) + 1.0 / (1.0 + abs(theta)) + self.alive_bonus
        broken = not np.abs(s).max() <= 1e3  # always-on failure (NaN compares False too)
        terminated = broken or (self.root_termination and self.root_failed(s))
        up = bool(self.up(s[None, 1:])[0])
        terminated |= self.fall_termination and self._was_up and not up  # fallen: success_rule's failure
        self._was_up |= up
        if broken:
            s = np.nan_to_num(s, nan=0.0, posinf=1e3, neginf=-1e3)
        if self.render_mode == "human":
            self.render()
        return s[1:].astype(np.float32), reward, bool(terminated), False, {"x": s[0]}

    @classmethod
    def root_failed(cls, state) -> np.ndarray:
        """The paper's root-node termination on states (..., d): torso height or tilt out of bounds."""
        y, th = state[..., 1], state[..., 2]
        return (y <= cls.root_height[0]) | (y >= cls.root_height[1]) | (np.abs(th) >= cls.root_angle)

    @property
    def obs_names(self) -> list[str]:
        """Axis labels of the observation entries, for plots."""
        q = [link.name for link in self.links[1:]]
        return ["y [m]", "theta [rad]", *[f"q_{n}" for n in q], "x' [m/s]", "y' [m/s]", "theta'", *[f"q'_{n}" for n in q]]

    # --- episode measures on observations (T+1, obs_dim) = [y, theta, q(J), x_dot, ...] -----------
    @classmethod
    def up(cls, obs: np.ndarray) -> np.ndarray:
        """(T,) whether the torso is inside the root's bounds: above root_height[0], |theta| < root_angle."""
        return (obs[:, 0] > cls.root_height[0]) & (np.abs(obs[:, 1]) < cls.root_angle)

    @classmethod
    def forward_distance(cls, obs: np.ndarray) -> float:
        """Forward distance walked upright: the observed torso x_dot integrated over the control
        steps that end with the torso up (observations carry no x; sliding or crawling does not count)."""
        return float(np.sum(obs[1:, len(cls.links) + 1] * cls.up(obs[1:])) * cls.dt)

    @classmethod
    def time_up(cls, obs: np.ndarray) -> float:
        """The longest time (s) the torso stays up without a break (getting up passes through the
        bounds briefly, so the first stretch up is not the one that counts); 0 if never up."""
        starts, ends = up_stretches(cls.up(obs))
        return float((ends - starts).max(initial=0) * cls.dt)

    @classmethod
    def success_rule(cls, min_distance: float = 1.0):
        """(obs, failed) -> bool, the getting-up and push tasks' success: the torso gets up, never
        leaves the bounds again (it does not fall), the episode runs to the time limit, and the
        torso moves at least `min_distance` m forward from the moment it was first up."""
        def success(obs: np.ndarray, failed: bool) -> bool:
            up = cls.up(obs)
            starts = up_stretches(up)[0]
            if failed or not len(starts):
                return False
            i = int(starts[0])  # the moment it was up
            return bool(up[i:].all()) and cls.forward_distance(obs[i:]) >= min_distance
        return success

    _supine_cache: dict = {}

    @classmethod
    def named_starts(cls) -> dict:
        """Named start states as data: 'standing' (Gym's start), 'supine' (lying on its back,
        settled at rest on the ground) and, where `push_speed` is set, 'pushed'."""
        n = len(cls.links) - 1
        standing = np.zeros(2 * (3 + n))
        standing[1] = cls._centre_y0()
        if cls not in cls._supine_cache:
            cls._supine_cache[cls] = cls._settle(cls._supine_pose())
        starts = {"standing": standing, "supine": cls._supine_cache[cls]}
        if cls.push_speed is not None:
            starts["pushed"] = standing.copy()
            starts["pushed"][3 + n] = cls.push_speed  # every link moves with the torso
        return starts

    @classmethod
    def _centre_y0(cls):
        return (cls.links[0].a[1] + cls.links[0].b[1]) / 2

    @classmethod
    def _supine_pose(cls):
        """Lying on the back (theta = +90 deg: the front faces up), joints straight, ankles at
        their limit, lifted so that nothing touches the ground."""
        n = len(cls.links) - 1
        s = np.zeros(2 * (3 + n))
        s[2] = math.pi / 2
        for j, l in enumerate(cls.links[1:]):
            s[3 + j] = min(max(0.0, l.limits[0]), l.limits[1])
        s[1] = 0.01 - float(cls.constraint(s[None])[0, :2 * len(cls.links)].min())  # lowest end 1 cm up
        return s

    @classmethod
    def _settle(cls, s, seconds: float = 3.0):
        env = cls()
        env._build()
        env._set_state(s)
        for _ in range(int(seconds / env.dt)):
            env.step(np.zeros(env.n_joints))
        out = env.state
        out[3 + env.n_joints:] = 0.0  # at rest
        out[0] = 0.0
        return out

    def render(self):
        W, H, scale = 500, 300, 120.0  # pixels; pixels per metre
        pygame, surf = self._canvas(W, H)
        if surf is None:
            return None
        cam = self.bodies[0].position.x
        ground = H - 30

        def px(p):
            return int(W / 2 + (p[0] - cam) * scale), int(ground - p[1] * scale)

        pygame.draw.line(surf, (0, 0, 0), (0, ground), (W, ground), 2)
        for k in range(-3, 4):  # ticks every metre so forward motion is visible
            gx = math.floor(cam) + k
            pygame.draw.line(surf, (150, 150, 150), px((gx, 0)), px((gx, -0.1)), 1)
        for body, shape in zip(self.bodies, [s for s in self.space.shapes if s.body is not self.space.static_body]):
            a, b = body.local_to_world(shape.a), body.local_to_world(shape.b)
            width = max(2, int(2 * shape.radius * scale))
            pygame.draw.line(surf, (70, 110, 200), px(a), px(b), width)
            for p in (a, b):
                pygame.draw.circle(surf, (70, 110, 200), px(p), width // 2)
        return self._present(pygame, surf)


class Hopper(PlanarRobot):
    """
    ## Description
    The 2-D one-legged hopper of Gym/MuJoCo (paper Appendix B.2) rebuilt in pymunk: torso,
    thigh, leg and foot capsules on hip, knee and ankle hinges. The task is to move forward
    (+x) fast; the paper's version starts lying on its back (`options={"start": "supine"}`).

    ## Action Space
    `Box(-1, 1, (3,), float32)`: hip, knee and ankle torque, x 200 N m.

    ## Observation Space
    `Box(-inf, inf, (11,), float32)`: [y, theta, q_hip, q_knee, q_ankle, x_dot, y_dot,
    theta_dot, q_dot_hip, q_dot_knee, q_dot_ankle]; y the torso centre height (m, 1.25 standing),
    angles in rad counter-clockwise (theta > 0 leans back; the negatives of Gym's), velocities
    in m/s and rad/s. No global x (the policy must not depend on it).

    ## Rewards
    `r = x_dot - 0.001 * |a|^2 + 1 / (1 + |theta|) + 1` per step, a the action in [-1, 1]^3.

    ## Starting State
    `options["start"]`: "standing" (default; Gym's pose) or "supine" (lying on its back, settled
    at rest), each plus uniform noise in [-0.005, 0.005]; or exactly `options["state"]`, the
    12-number state [x, y, theta, q(3), x_dot, y_dot, theta_dot, q_dot(3)].

    ## Episode End
    Terminated if the simulation blows up (non-finite or |state| > 1e3). With
    `root_termination=True` also when the torso height leaves (0.7, 1.8) m or |theta| >= 0.8
    rad (the paper's root node). With `fall_termination=True` also once the torso, having
    been up (height above 0.7 m, |theta| < 0.8 rad), is no longer up: it has fallen, and
    `success_rule` can no longer hold (Gym's `terminate_when_unhealthy`, from the first up).
    Truncated at 1000 steps by the registered time limit.

    ## Arguments
    `gymnasium.make("RelayHopper-v0", render_mode=None, root_termination=False,
    fall_termination=False)`.

    ## Version History
    v0: first version. Masses from MuJoCo Hopper-v5 (3.665, 4.058, 2.781, 5.316 kg); joint
    limits hip and knee [0, 150] deg, ankle [-45, 45] deg; no armature (pymunk has none), so it
    is twitchier than MuJoCo's and policies do not transfer between the two.
    """

    links = (
        Link("torso", (0.0, 1.45), (0.0, 1.05), 0.05, 3.665),
        Link("thigh", (0.0, 1.05), (0.0, 0.6), 0.05, 4.058, 0, (0.0, 1.05), (0.0, math.radians(150)), 200.0),
        Link("leg", (0.0, 0.6), (0.0, 0.1), 0.04, 2.781, 1, (0.0, 0.6), (0.0, math.radians(150)), 200.0),
        Link("foot", (-0.13, 0.1), (0.26, 0.1), 0.06, 5.316, 2, (0.0, 0.1), (-math.radians(45), math.radians(45)),
             200.0),
    )


def _walker_links() -> tuple:
    """Torso, then the right and the left leg of (thigh, leg, foot), Gym Walker2d's geometry."""
    leg = (("thigh", (0.0, 1.05), (0.0, 0.6), 0.05, 3.927, (0.0, 1.05), (0.0, math.radians(150))),
           ("leg", (0.0, 0.6), (0.0, 0.1), 0.04, 2.714, (0.0, 0.6), (0.0, math.radians(150))),
           ("foot", (0.0, 0.1), (0.2, 0.1), 0.06, 2.945, (0.0, 0.1), (-math.radians(45), math.radians(45))))
    links = [Link("torso", (0.0, 1.45), (0.0, 1.05), 0.05, 3.534)]
    for side in ("right", "left"):
        parent = 0
        for name, a, b, r, m, anchor, limits in leg:
            links.append(Link(f"{side}_{name}", a, b, r, m, parent, anchor, limits, 100.0))
            parent = len(links) - 1
    return tuple(links)


class Walker2D(PlanarRobot):
    """
    ## Description
    The 2-D biped of Gym/MuJoCo's Walker2d (paper Appendices B.3, B.4) rebuilt in pymunk: a
    torso and two legs of thigh, leg and foot capsules; hips, knees and ankles are hinges. The
    task is to move forward (+x) without falling, from a standing start with a backward push
    (`options={"start": "pushed"}`, x_dot = -2.25 m/s) or lying on its back (`"supine"`).

    ## Action Space
    `Box(-1, 1, (6,), float32)`: right hip, knee, ankle, left hip, knee, ankle torque, x 100 N m.

    ## Observation Space
    `Box(-inf, inf, (17,), float32)`: [y, theta, q(6), x_dot, y_dot, theta_dot, q_dot(6)], the
    joints in action order; units and sign conventions as the Hopper's (angles counter-clockwise,
    the negatives of Gym's). No global x.

    ## Rewards
    `r = x_dot - 0.001 * |a|^2 + 1 / (1 + |theta|) + 1` per step.

    ## Starting State
    `options["start"]`: "standing" (default), "pushed" or "supine", each plus uniform noise in
    [-0.005, 0.005]; or exactly `options["state"]` (18 numbers).

    ## Episode End
    Terminated if the simulation blows up. With `root_termination=True` also when the torso
    height leaves (0.8, 2.0) m or |theta| >= 1 rad (the paper's root node). With
    `fall_termination=True` also once the torso, having been up (height above 0.8 m, |theta| < 1
    rad), is no longer up: it has fallen, and `success_rule` can no longer hold (Gym's
    `terminate_when_unhealthy`, from the first up).
    Truncated at 1000 steps.

    ## Arguments
    `gymnasium.make("RelayWalker2D-v0", render_mode=None, root_termination=False,
    fall_termination=False)`.

    ## Version History
    v0: first version. Masses from MuJoCo Walker2d-v5 (torso 3.534, thigh 3.927, leg 2.714, foot
    2.945 kg); limits as the Hopper's; the legs do not collide with each other (as in Gym).
    """

    root_height = (0.8, 2.0)
    root_angle = 1.0
    push_speed = -2.25  # the least push (0.25 m/s steps) no root of seeds 0-9 survives alone in over half its rollouts
    links = _walker_links()


def _humanoid_links() -> tuple:
    """Torso with head, two legs (hip, knee, ankle), two arms (shoulder, elbow): 10 hinges."""
    r = math.radians
    links = [Link("torso", (0.0, 1.6), (0.0, 1.0), 0.08, 10.0)]
    for side in ("right", "left"):
        hip = len(links)
        links += [Link(f"{side}_thigh", (0.0, 1.0), (0.0, 0.55), 0.06, 4.0, 0, (0.0, 1.0), (r(-30), r(120)), 100.0),
                  Link(f"{side}_shin", (0.0, 0.55), (0.0, 0.1), 0.05, 3.0, hip, (0.0, 0.55), (r(-150), 0.0), 100.0),
                  Link(f"{side}_foot", (-0.05, 0.1), (0.15, 0.1), 0.05, 1.5, hip + 1, (0.0, 0.1), (r(-45), r(45)), 50.0)]
    for side in ("right", "left"):
        shoulder = len(links)
        links += [Link(f"{side}_upper_arm", (0.0, 1.45), (0.0, 1.15), 0.04, 1.5, 0, (0.0, 1.45), (r(-60), r(170)), 25.0),
                  Link(f"{side}_forearm", (0.0, 1.15), (0.0, 0.9), 0.035, 1.0, shoulder, (0.0, 1.15), (0.0, r(150)),
                       25.0)]
    return tuple(links)


class PlanarHumanoid(PlanarRobot):
    """
    ## Description
    A reduced planar humanoid standing in for the paper's 3-D humanoid (Appendix B.5): a torso
    with head, two legs (hip, knee, ankle) and two arms (shoulder, elbow), 10 hinges. The task
    is to walk forward (+x) without falling.

    The paper's node 0 learns to walk with the motion restricted to the sagittal plane; node 1
    learns in full space. A planar robot is always in its sagittal plane, so the constraint
    lifted here is a 2-D stand-in with the property that matters, a coordinate the free robot can
    come back to: `lock` narrows named hinges to a range (below), and `lock_cost` charges their
    commands. The default is the unconstrained robot.

    ## Action Space
    `Box(-1, 1, (10,), float32)`: right hip, knee, ankle, left hip, knee, ankle (x 100, 100, 50
    N m), right shoulder, elbow, left shoulder, elbow (x 25 N m).

    ## Observation Space
    `Box(-inf, inf, (25,), float32)`: [y, theta, q(10), x_dot, y_dot, theta_dot, q_dot(10)],
    units and conventions as the Hopper's (angles counter-clockwise). No global x.

    ## Rewards
    `r = x_dot - 0.001 * |a|^2 + 1 / (1 + |theta|) + 1` per step (the upright term stands in for
    the paper's centre-of-mass deviation, which is 0 in the plane).

    ## Starting State
    `options["start"]`: "standing" (default) or "supine", plus uniform noise in [-0.005, 0.005];
    or exactly `options["state"]` (26 numbers).

    ## Episode End
    Terminated if the simulation blows up. With `root_termination=True` also when the torso
    centre height leaves (0.9, 2.0) m or |theta| >= 1 rad. With `fall_termination=True` also
    once the torso, having been up (height above 0.9 m, |theta| < 1 rad), is no longer up: it
    has fallen, and `success_rule` can no longer hold (Gym's `terminate_when_unhealthy`, from
    the first up).
    Truncated at 1000 steps.

    ## Arguments
    `gymnasium.make("RelayPlanarHumanoid-v0", render_mode=None, root_termination=False,
    fall_termination=False, lock=(), lock_cost=0.0)`. `lock` narrows hinges, each named by its
    child link (right_thigh = right hip, right_shin = knee, right_foot = ankle, right_upper_arm =
    shoulder, right_forearm = elbow; left_ alike): a sequence of names locks each at the standing pose (q = 0), a mapping
    name -> (lo, hi) rad limits it to that range inside its own limits (lo == hi: locked at lo).
    The motor torque still acts (a lock takes it up); starts are clipped into the ranges (a
    locked hinge starts at rest). Inside the ranges the physics is the unconstrained robot's.
    `lock_cost` >= 0 charges each narrowed hinge's command a_j lock_cost * a_j^2 a step in the
    reward, so that a policy trained under `lock` leaves those hinges unpowered (its torque there
    acts only once the ranges are lifted).

    ## Version History
    v0: first version; masses and sizes are round numbers of an adult's proportions, not a
    published model.
    """

    links = _humanoid_links()
    root_height = (0.9, 2.0)
    root_angle = 1.0

    def __init__(self, render_mode: str | None = None, root_termination: bool = False,
                 fall_termination: bool = False, lock=(), lock_cost: float = 0.0):
        if not lock_cost >= 0:
            raise ValueError(f"lock_cost must be >= 0, got {lock_cost}")
        self.lock_cost = float(lock_cost)
        self.lock = self.lock_ranges(lock)
        self._locked = sorted(self.lock)
        super().__init__(render_mode, root_termination, fall_termination)

    @classmethod
    def lock_ranges(cls, lock) -> dict:
        """`lock` (names, or name -> (lo, hi)) as {hinge index j (child link j + 1): (lo, hi)};
        ValueError for a name that is no hinge's, or a range outside that hinge's limits."""
        if isinstance(lock, str):
            raise ValueError(f"lock must be a sequence of link names or a mapping name -> (lo, hi), got {lock!r}")
        items = lock.items() if isinstance(lock, dict) else ((name, (0.0, 0.0)) for name in lock)
        names = [l.name for l in cls.links[1:]]
        out = {}
        for name, rng in items:
            if name not in names:
                raise ValueError(f"lock: unknown link {name!r} (the torso has no hinge); choose from {', '.join(names)}")
            j = names.index(name)
            lo, hi = (float(v) for v in rng)
            limits = cls.links[j + 1].limits
            if not limits[0] <= lo <= hi <= limits[1]:
                raise ValueError(f"lock: {name}'s range ({lo:.4g}, {hi:.4g}) must satisfy lo <= hi inside its limits "
                                 f"({limits[0]:.4g}, {limits[1]:.4g}) rad")
            out[j] = (lo, hi)
        return out

    def _build(self):
        super()._build()
        if self.lock:
            limits = {c.b: c for c in self.space.constraints if isinstance(c, pymunk.RotaryLimitJoint)}
            for j, (lo, hi) in self.lock.items():
                limits[self.bodies[j + 1]].min, limits[self.bodies[j + 1]].max = lo, hi

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        if self.lock_cost > 0 and self._locked:
            a = np.clip(np.asarray(action, dtype=np.float64).reshape(self.n_joints)[self._locked], -1.0, 1.0)
            reward -= self.lock_cost * float(a @ a)
        return obs, reward, terminated, truncated, info

    def _set_state(self, s):
        if self.lock:
            s = np.array(s, dtype=np.float64, copy=True)
            n = self.n_joints
            for j, (lo, hi) in self.lock.items():
                s[3 + j] = min(max(s[3 + j], lo), hi)
                if lo == hi:
                    s[6 + n + j] = 0.0
        super()._set_state(s)


class LateralHumanoid(PlanarHumanoid):
    """
    ## Description
    The humanoid of Appendix B.5 reduced to the sagittal plane plus one frontal-plane degree of
    freedom: `PlanarHumanoid` and a lean `phi` out of the sagittal plane, an inverted pendulum
    about the feet that the robot balances with a lateral command `a_lat`,
    `phi'' = lean_omega^2 sin(phi) - lean_damping phi' + lean_gain a_lat` (semi-implicit Euler at
    the physics substeps). The lean does not act on the planar bodies.

    The paper's node 0 learns to walk with the motion held on the sagittal plane. `plane=True` is
    that constraint: the plane holds phi, `phi'' = -plane_k phi - 2 sqrt(plane_k) phi' +
    plane_noise * white noise` (critically damped, std ~0.02 rad, 0.1 rad/s), and a_lat does nothing,
    so a policy trained there meets small leans it cannot learn to balance. Lifted, the lean falls
    unless a_lat holds it, and a robot brought back near phi = 0 is where the held gait works again.

    The arms are narrowed to `arms` (PlanarHumanoid's `lock`, in both physics: a gait does not
    need them, and the same ranges in both leave node 0 no stop of its own to lean on).

    ## Action Space
    `Box(-1, 1, (11,), float32)`: PlanarHumanoid's 10 commands, then a_lat.

    ## Observation Space
    `Box(-inf, inf, (27,), float32)`: PlanarHumanoid's 25 entries, then phi (rad), phi' (rad/s).

    ## Rewards
    PlanarHumanoid's, `- lean_cost * a_lat^2 - 0.2 |phi|` (B.5's -0.2 |c_y|, with c_y ~ 1 m * phi).

    ## Starting State
    PlanarHumanoid's, with phi, phi' uniform in [-0.005, 0.005]; or exactly `options["state"]` (28 numbers).

    ## Episode End
    PlanarHumanoid's, where "up" also needs |phi| < phi_max (0.5 rad) and the root also fails at |phi| >= phi_max.

    ## Arguments
    `gymnasium.make("RelayLateralHumanoid-v0", render_mode=None, root_termination=False,
    fall_termination=False, lock=LateralHumanoid.arms, lock_cost=0.0, plane=False)`.

    ## Version History
    v0: first version; the lean's constants are round numbers (a 1.5 rad/s fall rate is a 4.4 m
    pendulum's), not a published model.
    """

    lean_omega, lean_damping, lean_gain, lean_cost, phi_max = 1.5, 0.5, 4.0, 1.0, 0.5
    plane_k, plane_noise = 25.0, 0.45
    arms = {"right_upper_arm": (-0.2, 0.2), "left_upper_arm": (-0.2, 0.2), "right_forearm": (0.0, 0.2),
            "left_forearm": (0.0, 0.2)}  # rad: shoulders near hanging, elbows nearly straight

    def __init__(self, render_mode: str | None = None, root_termination: bool = False,
                 fall_termination: bool = False, lock=arms, lock_cost: float = 0.0, plane: bool = False):
        self.phi, self.phi_dot, self.plane = 0.0, 0.0, bool(plane)
        super().__init__(render_mode, root_termination, fall_termination, lock, lock_cost)
        self.action_space = spaces.Box(-1.0, 1.0, (self.n_joints + 1,), np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, (2 * (3 + self.n_joints) + 1,), np.float32)

    @property
    def state(self) -> np.ndarray:
        return np.concatenate([super().state, [self.phi, self.phi_dot]])

    @classmethod
    def named_starts(cls) -> dict:
        return {k: np.concatenate([v, [0.0, 0.0]]) for k, v in PlanarHumanoid.named_starts().items()}

    def _set_state(self, s):
        super()._set_state(np.asarray(s, float)[:-2])
        self.phi, self.phi_dot = float(s[-2]), float(s[-1])

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(self.n_joints + 1), -1.0, 1.0)
        h = self.dt / self.substeps
        for _ in range(self.substeps):  # semi-implicit Euler
            if self.plane:  # held: a_lat has no effect, phi is noise the policy cannot steer
                acc = (-self.plane_k * self.phi - 2 * math.sqrt(self.plane_k) * self.phi_dot
                       + self.plane_noise * self.np_random.normal() / math.sqrt(h))
            else:
                acc = self.lean_omega ** 2 * math.sin(self.phi) - self.lean_damping * self.phi_dot + self.lean_gain * a[-1]
            self.phi_dot += h * acc
            self.phi += h * self.phi_dot
        obs, reward, terminated, truncated, info = super().step(a[:-1])
        return obs, reward - self.lean_cost * a[-1] ** 2 - 0.2 * abs(self.phi), terminated, truncated, info

    @classmethod
    def up(cls, obs: np.ndarray) -> np.ndarray:
        return PlanarHumanoid.up(obs) & (np.abs(obs[:, -2]) < cls.phi_max)

    @classmethod
    def root_failed(cls, state) -> np.ndarray:
        return PlanarHumanoid.root_failed(state) | (np.abs(state[..., -2]) >= cls.phi_max)

    @property
    def obs_names(self) -> list[str]:
        return super().obs_names + ["phi [rad]", "phi'"]

    def _present(self, pygame, surf):
        """The planar picture plus the lean seen from the front (bottom right): a pole at phi, red past phi_max,
        its feet marked with the plane's limits +-phi_max."""
        W, H = surf.get_size()
        base, length, grey = (W - 40, H - 45), 60, (200, 200, 200)
        pole = (200, 40, 40) if abs(self.phi) >= self.phi_max else (70, 110, 200)
        for end, colour, width in ((self.phi_max, grey, 2), (-self.phi_max, grey, 2), (self.phi, pole, 6)):
            tip = (base[0] + length * math.sin(end), base[1] - length * math.cos(end))
            pygame.draw.line(surf, colour, base, tip, width)
        return super()._present(pygame, surf)


def record_episode(env: gym.Env, policy, path, max_steps: int = 1000, every: int = 2, fps: int = 30,
                   seed: int | None = None, options: dict | None = None) -> int:
    """Run `policy(obs) -> action` in an env made with render_mode="rgb_array" and write every
    `every`-th frame to a GIF at `path` (pillow, from the render extra). Returns the steps run."""
    try:
        from PIL import Image
    except ImportError as e:
        raise gym.error.DependencyNotInstalled('pillow is needed to write a GIF: pip install -e ".[render]"') from e
    obs, _ = env.reset(seed=seed, options=options)
    frames, t = [env.render()], 0
    for t in range(1, max_steps + 1):
        obs, _, term, trunc, _ = env.step(policy(obs))
        if t % every == 0:
            frames.append(env.render())
        if term or trunc:
            break
    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return t


gym.register(id="RelayCartpoleSwingUp-v0", entry_point=f"{__name__}:CartpoleSwingUp", max_episode_steps=400)
gym.register(id="RelayHopper-v0", entry_point=f"{__name__}:Hopper", max_episode_steps=1000)
gym.register(id="RelayWalker2D-v0", entry_point=f"{__name__}:Walker2D", max_episode_steps=1000)
gym.register(id="RelayPlanarHumanoid-v0", entry_point=f"{__name__}:PlanarHumanoid", max_episode_steps=1000)
gym.register(id="RelayLateralHumanoid-v0", entry_point=f"{__name__}:LateralHumanoid", max_episode_steps=1000)
