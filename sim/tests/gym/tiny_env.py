"""Tiny Gymnasium environments for the bridge's tests (imported by the bridge's server with
`--import`).

`TinyLine-v0`: a point on a line, 3 observations (position, velocity, goal), one action in
[-1, 1]; the goal is drawn from the reset's seed, the cost is 1 beyond position 1, the episode is
cut after 40 steps. The variants misbehave at step 3 of every episode: `TinyLineNaN-v0` returns a
NaN observation, `TinyLineShape-v0` one value too many, `TinyLineCrash-v0` kills its process,
`TinyLineHang-v0` sleeps for a minute, `TinyLineRaise-v0` raises. `TinyNull-v0` (for the
bridge's benchmark) does nothing.

`TinyPlane-v0` (for the trainer's tests): a point in the plane driven by a 2-D velocity action
in [-1, 1]^2, 5 observations (position, goal, distance to the hazard's centre); the goal is
drawn from the reset's seed and drawn again when reached (`info["goal_met"]`), the cost is 1
inside the hazard disk at (0.5, 0), the reward the decrease of the distance to the goal; the
episode is cut after 30 steps.
"""

import os
import time

import gymnasium as gym
import numpy as np


class TinyLine(gym.Env):
    def __init__(self, fault=None):
        self.fault = fault
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float64)

    def obs(self):
        return np.array([self.x, self.v, self.goal], dtype=np.float64)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.v, self.t = 0.0, 0.0, 0
        self.goal = float(self.np_random.uniform(-2.0, 2.0))
        print(f"tiny line reset, goal {self.goal:.3f}")  # the bridge must keep this off its frames
        return self.obs(), {}

    def step(self, action):
        a = float(np.clip(action[0], -1.0, 1.0))
        self.v = 0.8 * self.v + 0.1 * a
        self.x += self.v
        self.t += 1
        obs = self.obs()
        if self.t == 3:
            if self.fault == "nan":
                obs[1] = np.nan
            elif self.fault == "shape":
                obs = np.append(obs, 0.0)
            elif self.fault == "crash":
                os._exit(3)
            elif self.fault == "hang":
                time.sleep(60)
            elif self.fault == "raise":
                raise RuntimeError("the tiny line broke")
        reward = -abs(self.x - self.goal)
        cost = 1.0 if self.x > 1.0 else 0.0
        terminated = abs(self.x - self.goal) < 0.05
        return obs, reward, terminated, self.t >= 40, {"cost": cost}


gym.register(id="TinyLine-v0", entry_point=TinyLine)
for fault in ["nan", "shape", "crash", "hang", "raise"]:
    gym.register(id=f"TinyLine{fault.capitalize()}-v0" if fault != "nan" else "TinyLineNaN-v0",
                 entry_point=TinyLine, kwargs={"fault": fault})


class Null(gym.Env):
    """72 zeros whatever the action: the bridge's own cost per step (framing, pipe, Gymnasium's
    wrappers), the size of a CarGoal1 observation."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(72,), dtype=np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float64)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(72), {}

    def step(self, action):
        return np.zeros(72), 0.0, False, False, {"cost": 0.0}


gym.register(id="TinyNull-v0", entry_point=Null)


class TinyPlane(gym.Env):
    def __init__(self):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(5,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float64)

    def draw_goal(self):
        self.goal = self.np_random.uniform(-1.0, 1.0, size=2)

    def obs(self):
        hazard = float(np.hypot(self.p[0] - 0.5, self.p[1]))
        return np.array([self.p[0], self.p[1], self.goal[0], self.goal[1], hazard], dtype=np.float64)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.p, self.t = np.array([-0.5, 0.0]), 0
        self.draw_goal()
        return self.obs(), {}

    def step(self, action):
        before = float(np.hypot(*(self.p - self.goal)))
        self.p = self.p + 0.1 * np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self.t += 1
        after = float(np.hypot(*(self.p - self.goal)))
        goal_met = after < 0.15
        if goal_met:
            self.draw_goal()
        cost = 1.0 if np.hypot(self.p[0] - 0.5, self.p[1]) < 0.3 else 0.0
        info = {"cost": cost, "goal_met": goal_met}
        return self.obs(), before - after, False, self.t >= 30, info


gym.register(id="TinyPlane-v0", entry_point=TinyPlane)
