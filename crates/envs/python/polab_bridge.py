"""polab's Gymnasium bridge: serves one Gymnasium environment over stdin/stdout.

polab runs this file with `python -c <source> <config-json>`; it is embedded in the polab binary,
so nothing needs installing besides Gymnasium. The protocol is described in
`crates/envs/src/bridge.rs`: frames of a u32 little-endian length and a payload whose first byte
names the message. Requests: `R` reset (u8 has_seed, u64 seed), `S` step (f32 action in [-1, 1]
per component), `X` set state (f64 per component). Replies: `H` hello (u32 obs dim, u32 action
dim, f64 lower and upper observation bounds), `O` observation (f32 per component), `T` step
(f64 reward, f64 cost, u8 terminated, u8 truncated, f32 observation), `E` error (UTF-8 text).
The helper exits when its stdin closes, so it never outlives polab.
"""

import json
import os
import struct
import sys
import traceback

PIP = 'pip install "gymnasium[mujoco]"'

# The protocol owns file descriptor 1: keep a private copy of it and point fd 1 at stderr, so
# that anything Gymnasium, MuJoCo or their C libraries print cannot corrupt a frame.
_out = os.fdopen(os.dup(1), "wb")
os.dup2(2, 1)
sys.stdout = sys.stderr
_in = sys.stdin.buffer


def send(payload):
    _out.write(struct.pack("<I", len(payload)) + payload)
    _out.flush()


def fail(message):
    send(b"E" + message.encode("utf-8", "replace"))


def receive():
    header = _in.read(4)
    if len(header) < 4:
        # polab closed the pipe (it is done, or it died): exit with it.
        sys.exit(0)
    (length,) = struct.unpack("<I", header)
    payload = _in.read(length)
    if len(payload) < length:
        sys.exit(0)
    return payload


def main():
    config = json.loads(sys.argv[1])
    try:
        import gymnasium as gym
        import numpy as np
        from gymnasium.spaces import Box
    except ImportError as e:
        fail(
            f"the Python at {sys.executable} cannot import {e.name}: run "
            f"`{sys.executable} -m {PIP}`, or set POLAB_PYTHON to an interpreter that has it"
        )
        return
    try:
        import mujoco

        # Without a handler MuJoCo appends its warnings to MUJOCO_LOG.TXT in the working
        # directory, which is the user's: send them to stderr with the rest instead.
        mujoco.set_mju_user_warning(lambda text: print(f"MuJoCo warning: {text}", file=sys.stderr))
    except ImportError:
        pass
    try:
        kwargs = dict(config["kwargs"])
        if config["max_episode_steps"] is not None:
            kwargs["max_episode_steps"] = config["max_episode_steps"]
        env = gym.make(config["id"], **kwargs)
    except Exception as e:
        fail(f"gymnasium.make({config['id']!r}) failed: {type(e).__name__}: {e}")
        return
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(obs_space, Box) or not isinstance(act_space, Box):
        fail(f"only Box spaces are bridged; {config['id']} has {obs_space} and {act_space}")
        return
    act_low = np.asarray(act_space.low, dtype=np.float64).ravel()
    act_high = np.asarray(act_space.high, dtype=np.float64).ravel()
    if not (np.isfinite(act_low).all() and np.isfinite(act_high).all()):
        fail(f"the action space {act_space} is unbounded: [-1, 1] cannot be rescaled to it")
        return
    act_half = 0.5 * (act_high - act_low)
    obs_low = np.asarray(obs_space.low, dtype=np.float64).ravel()
    obs_high = np.asarray(obs_space.high, dtype=np.float64).ravel()
    keep = config["keep"]
    if keep is None:
        keep = np.arange(obs_low.size)
    elif max(keep) >= obs_low.size:
        fail(f"keep index {max(keep)} is out of range: the observation has {obs_low.size} components")
        return
    keep = np.asarray(keep, dtype=np.intp)
    limit = config["x_velocity_limit"]

    def observation(obs):
        return np.asarray(obs, dtype=np.float64).ravel()[keep].astype("<f4").tobytes()

    def cost(info):
        if limit is None:
            return float(info.get("cost", 0.0))
        if "x_velocity" not in info:
            raise KeyError(f"x_velocity_limit is set but {config['id']} reports no info['x_velocity']")
        return 1.0 if info["x_velocity"] > limit else 0.0

    send(
        b"H"
        + struct.pack("<II", keep.size, act_low.size)
        + obs_low[keep].astype("<f8").tobytes()
        + obs_high[keep].astype("<f8").tobytes()
    )
    step_header = struct.Struct("<ddBB")
    while True:
        payload = receive()
        op = payload[:1]
        try:
            if op == b"S":
                action = np.frombuffer(payload, dtype="<f4", offset=1).astype(np.float64)
                action = act_low + (action + 1.0) * act_half
                obs, reward, terminated, truncated, info = env.step(
                    action.astype(act_space.dtype).reshape(act_space.shape)
                )
                send(
                    b"T"
                    + step_header.pack(float(reward), cost(info), bool(terminated), bool(truncated))
                    + observation(obs)
                )
            elif op == b"R":
                has_seed, seed = struct.unpack_from("<BQ", payload, 1)
                obs, _ = env.reset(seed=seed if has_seed else None)
                send(b"O" + observation(obs))
            elif op == b"X":
                state = np.frombuffer(payload, dtype="<f8", offset=1).copy()
                inner = env.unwrapped
                if hasattr(inner, "set_state") and hasattr(inner, "model"):
                    # MuJoCo environments: the state is qpos followed by qvel.
                    nq, nv = inner.model.nq, inner.model.nv
                    if state.size != nq + nv:
                        raise ValueError(f"the state has {state.size} components, qpos and qvel {nq} + {nv}")
                    inner.set_state(state[:nq], state[nq:])
                else:
                    # Classic control (Pendulum, ...): the state is a plain array attribute.
                    inner.state = state
                send(b"O" + observation(inner._get_obs()))
            else:
                fail(f"unknown request {op!r}")
        except Exception as e:
            fail(f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=4)}")


if __name__ == "__main__":
    main()
