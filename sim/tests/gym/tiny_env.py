"""Tiny Gymnasium environments for the bridge's tests (imported by the bridge's server with
`--import`).

`TinyLine-v0`: a point on a line, 3 observations (position, velocity, goal), one action in
[-1, 1]; the goal is drawn from the reset's seed, the cost is 1 beyond position 1, the episode is
cut after 40 steps. The variants misbehave at step 3 of every episode: `TinyLineNaN-v0` returns a
NaN observation, `TinyLineShape-v0` one value too many, `TinyLineCrash-v0` kills its process,
`TinyLineHang-v0` sleeps for a minute, `TinyLineRaise-v0` raises. `TinyNull-v0` (for the
bridge's benchmark) does nothing.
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
