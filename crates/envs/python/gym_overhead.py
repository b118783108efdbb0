"""Steps per second of Gymnasium environments alone, in Python: the baseline of the bridge.

`polab envs bench gym:ID` measures the same loop through polab's bridge (random actions drawn
beforehand, reset at episode ends, one thread); the difference is the bridge's overhead.

    $POLAB_PYTHON crates/envs/python/gym_overhead.py Pendulum-v1 HalfCheetah-v5 --seconds 5
"""

import argparse
import sys
import time

import gymnasium as gym
import mujoco
import numpy as np

# As in the bridge's helper: MuJoCo's warnings to stderr, not to MUJOCO_LOG.TXT in the working
# directory.
mujoco.set_mju_user_warning(lambda text: print(f"MuJoCo warning: {text}", file=sys.stderr))


def steps_per_second(env_id, seconds):
    env = gym.make(env_id)
    rng = np.random.default_rng(0)
    low, high = env.action_space.low, env.action_space.high
    actions = rng.uniform(low, high, size=(4096, *env.action_space.shape)).astype(env.action_space.dtype)
    env.reset(seed=0)
    steps = 0
    started = time.perf_counter()
    while time.perf_counter() - started < seconds:
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        steps += len(actions)
    return steps / (time.perf_counter() - started)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("ids", nargs="+", help="Gymnasium ids, such as HalfCheetah-v5")
    parser.add_argument("--seconds", type=float, default=1.0, help="seconds of stepping per id")
    args = parser.parse_args()
    print(f"{'id':<22} {'steps/s':>14} {'ns/step':>10}")
    for env_id in args.ids:
        rate = steps_per_second(env_id, args.seconds)
        print(f"{'gym:' + env_id:<22} {rate:>14.0f} {1e9 / rate:>10.1f}")


if __name__ == "__main__":
    main()
