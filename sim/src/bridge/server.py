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
    while True:
        op = read(1)
        try:
            if op == b"R":
                (seed,) = struct.unpack("<Q", read(8))
                obs, _info = env.reset(seed=seed)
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
                observation(obs, np, reward, cost, terminated, truncated, goal)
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
