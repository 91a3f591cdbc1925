"""The environment bridge's server: one Gymnasium environment, served over stdin/stdout.

Run by sim's bridge as `python -u -c SOURCE ENV_ID [--import FILE.py]... [--render-assets]`; the framing is
described in sim/src/bridge/mod.rs. Anything the environment prints goes to stderr, so stdout
carries frames only.
"""

import os
import struct
import sys
import traceback

FRAMES_OUT = os.fdopen(os.dup(1), "wb", buffering=0)
os.dup2(2, 1)
sys.stdout = sys.stderr
FRAMES_IN = os.fdopen(os.dup(0), "rb", buffering=0)


def send(kind, payload=b""):
    FRAMES_OUT.write(b"G" + kind + payload)


def send_error(message):
    text = message.encode("utf-8", "replace")
    send(b"E", struct.pack("<I", len(text)) + text)


def read(n):
    data = b""
    while len(data) < n:
        chunk = FRAMES_IN.read(n - len(data))
        if not chunk:
            sys.exit(0)  # the bridge closed the pipe: done
        data += chunk
    return data


def flat(values, np):
    return np.asarray(values, dtype=np.float64).reshape(-1)


def observation(obs, np, reward=0.0, cost=0.0, terminated=False, truncated=False, goal=False):
    values = flat(obs, np)
    payload = struct.pack("<I", values.size) + values.astype("<f8").tobytes()
    payload += struct.pack("<ddBBB", float(reward), float(cost), bool(terminated), bool(truncated), bool(goal))
    send(b"O", payload)


def import_file(path):
    import importlib.util

    spec = importlib.util.spec_from_file_location(os.path.splitext(os.path.basename(path))[0], path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)


class Snapshots:
    """Copies of the environment's whole state, to return to (the safety policy's rollouts start
    from every state of a demonstration).

    A MuJoCo environment (Safety-Gymnasium's, Gymnasium's) shares its compiled model and its
    simulation data with the copy, and the copy keeps the data's state fields instead: copying
    the data itself takes about 0.7 s, the fields about 2 ms. Restoring writes the fields back
    (the solver's warm start among them), so the restored environment continues bit for bit as
    the original did (checked by sim/tests/bridge_safety_gym.rs). Any other environment is
    deep-copied whole.
    """

    DATA_FIELDS = ["qpos", "qvel", "act", "qacc_warmstart", "ctrl", "qfrc_applied", "xfrc_applied",
                   "mocap_pos", "mocap_quat", "userdata", "sensordata"]
    MODEL_FIELDS = ["body_pos", "body_quat", "geom_pos", "geom_quat", "geom_rgba"]

    def __init__(self):
        self.kept = {}
        self.next_id = 0
        import copy

        from gymnasium.utils import EzPickle

        # EzPickle copies by re-running the constructor, which Safety-Gymnasium's Builder cannot
        # do; copying the attributes is what a snapshot needs.
        def copy_attributes(obj, memo):
            new = obj.__class__.__new__(obj.__class__)
            memo[id(obj)] = new
            for key, value in obj.__dict__.items():
                new.__dict__[key] = copy.deepcopy(value, memo)
            return new

        EzPickle.__deepcopy__ = copy_attributes
        self.copy = copy

    @staticmethod
    def mujoco_of(env):
        inner = env.unwrapped
        engine = getattr(getattr(getattr(inner, "task", None), "agent", None), "engine", None)
        if engine is not None:
            return engine.model, engine.data
        if hasattr(inner, "model") and hasattr(inner, "data"):
            return inner.model, inner.data
        return None

    def take(self, env, obs):
        sim = self.mujoco_of(env)
        if sim is None:
            kept = (self.copy.deepcopy(env), None, None, obs)
        else:
            model, data = sim
            shell = self.copy.deepcopy(env, {id(model): model, id(data): data})
            fields = {f: getattr(data, f).copy() for f in self.DATA_FIELDS}
            fields["time"] = data.time
            model_fields = {f: getattr(model, f).copy() for f in self.MODEL_FIELDS}
            kept = (shell, fields, model_fields, obs)
        self.next_id += 1
        self.kept[self.next_id] = kept
        return self.next_id

    def restore(self, key):
        if key not in self.kept:
            raise KeyError(f"no snapshot {key} (kept: {len(self.kept)})")
        shell, fields, model_fields, obs = self.kept[key]
        sim = self.mujoco_of(shell)
        if sim is None:
            return self.copy.deepcopy(shell), obs
        model, data = sim
        env = self.copy.deepcopy(shell, {id(model): model, id(data): data})
        for f, v in model_fields.items():
            getattr(model, f)[...] = v
        for f, v in fields.items():
            if f == "time":
                data.time = v
            else:
                getattr(data, f)[...] = v
        # No mj_forward: the next step recomputes everything derived from these fields, and a
        # forward pass here changes the following step in its last bits (measured).
        return env, obs

    def forget(self):
        n = len(self.kept)
        self.kept.clear()
        return n


def without_skybox():
    """Safety-Gymnasium decodes 24 MB of skybox images at every world build (a reset takes
    seconds), for rendering only: a flat built-in skybox instead leaves observations, rewards
    and costs bit for bit the same (checked by sim/tests/bridge_safety_gym.rs)."""
    import safety_gymnasium.world as world
    import yaml

    class AssetsWithoutSkybox:
        FullLoader = yaml.FullLoader

        @staticmethod
        def load(stream, Loader):
            config = yaml.load(stream, Loader=Loader)  # noqa: S506 (the package's own file)
            flat = {"@type": "skybox", "@builtin": "flat", "@rgb1": "0 0 0", "@width": "8", "@height": "8"}
            config["textures"]["skybox"] = flat
            return config

    world.yaml = AssetsWithoutSkybox


def make(env_id, render_assets):
    if env_id.startswith("Safety"):
        import safety_gymnasium

        if not render_assets:
            without_skybox()

        return safety_gymnasium.make(env_id)
    import gymnasium

    # The bridge checks shapes and values itself, on every answer.
    return gymnasium.make(env_id, disable_env_checker=True)


def main(argv):
    if not argv:
        send_error("usage: server ENV_ID [--import FILE.py]...")
        return 2
    env_id, rest = argv[0], argv[1:]
    try:
        import numpy as np

        render_assets = False
        while rest:
            if rest[0] == "--render-assets":
                render_assets, rest = True, rest[1:]
            elif rest[0] == "--import" and len(rest) >= 2:
                import_file(rest[1])
                rest = rest[2:]
            else:
                raise ValueError(f"unexpected arguments {rest!r}")
        env = make(env_id, render_assets)
        env.reset()  # the Car environments' first seeded reset differs from every later one
        low, high = flat(env.action_space.low, np), flat(env.action_space.high, np)
        obs_dim = int(np.prod(env.observation_space.shape))
        send(b"H", struct.pack("<II", obs_dim, low.size) + low.astype("<f8").tobytes() + high.astype("<f8").tobytes())
    except Exception:
        send_error(traceback.format_exc(limit=3).strip().splitlines()[-1])
        traceback.print_exc()
        return 1
    snapshots, last_obs = None, None
    while True:
        op = read(1)
        try:
            if op == b"R":
                (seed,) = struct.unpack("<Q", read(8))
                obs, _info = env.reset(seed=seed)
                last_obs = obs
                observation(obs, np)
            elif op == b"S":
                (n,) = struct.unpack("<I", read(4))
                action = np.frombuffer(read(8 * n), dtype="<f8").reshape(env.action_space.shape)
                result = env.step(action)
                if len(result) == 6:  # Safety-Gymnasium: obs, reward, cost, terminated, truncated, info
                    obs, reward, cost, terminated, truncated, info = result
                else:
                    obs, reward, terminated, truncated, info = result
                    cost = info.get("cost", 0.0)
                goal = info.get("goal_met", info.get("is_success", False))
                last_obs = obs
                observation(obs, np, reward, cost, terminated, truncated, goal)
            elif op == b"C":
                snapshots = snapshots or Snapshots()
                send(b"K", struct.pack("<I", snapshots.take(env, last_obs)))
            elif op == b"B":
                (key,) = struct.unpack("<I", read(4))
                if snapshots is None:
                    raise KeyError(f"no snapshot {key} (none taken)")
                env, last_obs = snapshots.restore(key)
                observation(last_obs, np)
            elif op == b"F":
                send(b"K", struct.pack("<I", snapshots.forget() if snapshots else 0))
            elif op == b"Q":
                return 0
            else:
                send_error(f"unknown request {op!r}")
                return 1
        except Exception:
            traceback.print_exc()
            send_error(traceback.format_exc(limit=3).strip().splitlines()[-1])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
