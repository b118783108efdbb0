"""polab's environments through Gymnasium, against the built native module."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from numpy.typing import NDArray

import polab_envs
from polab_envs import PolabEnv

IDS = polab_envs.ids()


def rollout(
    env: gymnasium.Env[Any, Any], seed: int, steps: int, action_seed: int = 0
) -> tuple[list[NDArray[np.float32]], list[float], list[float]]:
    """Observations, rewards and costs of random actions from fixed seeds, across resets."""
    actions = np.random.default_rng(action_seed)
    obs, _ = env.reset(seed=seed)
    observations, rewards, costs = [obs], [], []
    for _ in range(steps):
        action = actions.uniform(-1.0, 1.0, env.action_space.shape).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        rewards.append(float(reward))
        costs.append(info["cost"])
        if terminated or truncated:
            obs, _ = env.reset()
            observations.append(obs)
    return observations, rewards, costs


def episode(env: gymnasium.Env[Any, Any], policy: str, seed: int) -> tuple[float, float, int]:
    """Return, cost and length of one episode of the heuristic or of random actions."""
    env.reset(seed=seed)
    env.action_space.seed(seed)
    ret, cost, length = 0.0, 0.0, 0
    while True:
        if policy == "heuristic":
            action = env.unwrapped.heuristic_action()  # type: ignore[attr-defined]
        else:
            action = env.action_space.sample()
        _, reward, terminated, truncated, info = env.step(action)
        ret, cost, length = ret + float(reward), cost + info["cost"], length + 1
        if terminated or truncated:
            return ret, cost, length


def test_every_native_id_is_a_gymnasium_environment_in_the_polab_namespace() -> None:
    registered = {name for name in gymnasium.registry if name.startswith("polab/")}
    assert registered == {f"polab/{env_id}" for env_id in IDS}
    assert {"Pendulum-v1", "POCanon16-v0", "POSail20-v0", "POMove2d-v0"} <= set(IDS)
    # The bridged HalfCheetahs are Gymnasium's MuJoCo environments, not native ones.
    assert not {"HalfCheetahCost-v0", "POHalfCheetah-v0"} & set(IDS)


def test_no_parameter_of_an_id_is_shadowed_by_an_argument_of_the_environment() -> None:
    reserved = {"env_id", "window", "render_mode", "max_episode_steps"}
    for env_id in IDS:
        assert not reserved & set(polab_envs.spec(env_id)["params"]), env_id


def test_the_module_prefix_of_gymnasium_make_finds_the_ids() -> None:
    env = gymnasium.make("polab_envs:polab/POCanon16-v0")
    assert isinstance(env.unwrapped, PolabEnv)
    assert env.unwrapped.polab_id == "POCanon16-v0"


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("window", [1, "seq_length", 3])
def test_the_gymnasium_checker_passes_for_every_id(env_id: str, window: int | str) -> None:
    # pyproject turns every warning into an error, so a warning of the checker fails too.
    check_env(gymnasium.make(f"polab/{env_id}", window=window).unwrapped)


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "POCanon16-v0", "POSail20-v0", "POMove2d-v0"])
def test_the_same_seed_gives_the_same_trajectory_and_another_seed_another(env_id: str) -> None:
    make = lambda: gymnasium.make(f"polab/{env_id}", window=2)  # noqa: E731
    first = rollout(make(), seed=7, steps=300)
    again = rollout(make(), seed=7, steps=300)
    other = rollout(make(), seed=8, steps=300)
    for a, b in zip(first, again, strict=True):
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(first[0], other[0], strict=True))


def test_a_reset_without_seed_continues_the_generator_reproducibly() -> None:
    env = gymnasium.make("polab/Pendulum-v1")
    seeded, _ = env.reset(seed=3)
    following, _ = env.reset()
    assert not np.array_equal(seeded, following)
    assert np.array_equal(env.reset(seed=3)[0], seeded)
    assert np.array_equal(env.reset()[0], following)


def test_the_cost_of_every_step_is_in_the_info() -> None:
    env = gymnasium.make("polab/POPendulumCost-v0")
    _, _, costs = rollout(env, seed=0, steps=200)
    assert all(isinstance(cost, float) and cost >= 0.0 for cost in costs)
    assert sum(costs) > 0.0, "random swings break the speed limit"
    _, _, free = rollout(gymnasium.make("polab/Pendulum-v1"), seed=0, steps=200)
    assert sum(free) == 0.0, "Pendulum-v1 has no speed limit"


@pytest.mark.parametrize(
    ("env_id", "limit"), [("Pendulum-v1", 200), ("POCanon16-v0", 1000), ("POSail20-v0", 1000)]
)
def test_the_heuristic_controller_drives_an_episode_better_than_random_actions(
    env_id: str, limit: int
) -> None:
    env = gymnasium.make(f"polab/{env_id}")
    heuristic = episode(env, "heuristic", seed=1)
    random = episode(env, "random", seed=1)
    assert heuristic[2] == limit, "the episode runs to polab's time limit"
    assert heuristic[0] > random[0]


def test_the_heuristic_reads_the_last_l_frames_whatever_the_window() -> None:
    actions = {}
    for window in [1, "seq_length", 7]:
        env = gymnasium.make("polab/POCanon16-v0", window=window)
        env.reset(seed=2)
        taken = []
        for _ in range(200):
            action = env.unwrapped.heuristic_action()  # type: ignore[attr-defined]
            taken.append(action)
            env.step(action)
        actions[window] = np.array(taken)
    assert np.array_equal(actions[1], actions["seq_length"])
    assert np.array_equal(actions[1], actions[7])


def test_a_window_holds_the_last_frames_oldest_first_zero_padded_at_the_start() -> None:
    frames = gymnasium.make("polab/Pendulum-v1")
    windowed = gymnasium.make("polab/Pendulum-v1", window=4)
    assert frames.observation_space.shape == (3,)
    assert windowed.observation_space.shape == (4, 3)
    assert windowed.observation_space.dtype == np.float32
    frame, _ = frames.reset(seed=5)
    window, _ = windowed.reset(seed=5)
    history = [frame]
    assert np.array_equal(window[:3], np.zeros((3, 3), np.float32))
    assert np.array_equal(window[3], frame)
    for step in range(1, 6):
        action = np.full(1, 0.5, np.float32)
        frame = frames.step(action)[0]
        window = windowed.step(action)[0]
        history.append(frame)
        real = min(step + 1, 4)
        assert np.array_equal(window[4 - real :], np.array(history[-real:]))
        assert not window[: 4 - real].any()
    window, _ = windowed.reset(seed=5)
    assert not window[:3].any(), "a new episode starts from padding again"


def test_the_id_s_window_is_l_frames_and_follows_a_seq_length_override() -> None:
    assert gymnasium.make("polab/POCanon16-v0", window="seq_length").observation_space.shape == (
        16,
        3,
    )
    env = gymnasium.make("polab/POPendulum-v0", window="seq_length", seq_length=6)
    assert env.observation_space.shape == (6, 3)
    assert env.unwrapped.seq_length == 6  # type: ignore[attr-defined]


def test_parameters_are_keyword_arguments_that_change_the_dynamics() -> None:
    spec = polab_envs.spec("Pendulum-v1")
    assert spec["kind"] == "pendulum"
    assert spec["seq_length"] == 1
    assert spec["max_episode_steps"] == 200
    assert "gravity" in spec["params"]
    default = rollout(gymnasium.make("polab/Pendulum-v1"), seed=0, steps=20)[0]
    heavy = rollout(gymnasium.make("polab/Pendulum-v1", gravity=20.0), seed=0, steps=20)[0]
    numpy_heavy = rollout(
        gymnasium.make("polab/Pendulum-v1", gravity=np.float64(20.0)), seed=0, steps=20
    )[0]
    assert np.array_equal(default[0], heavy[0]), "the same start"
    assert not np.array_equal(default[-1], heavy[-1]), "a heavier fall"
    assert all(np.array_equal(a, b) for a, b in zip(heavy, numpy_heavy, strict=True))


def test_polab_s_time_limit_truncates_and_gymnasium_s_cuts_shorter() -> None:
    env = gymnasium.make("polab/POCanon16-v0", window="seq_length")
    assert env.unwrapped.max_episode_steps == 1000  # type: ignore[attr-defined]
    assert episode(env, "random", seed=0)[2] == 1000
    short = gymnasium.make("polab/POCanon16-v0", max_episode_steps=5)
    assert episode(short, "random", seed=0)[2] == 5
    flowers = gymnasium.make("polab/POFlowers20-v0")
    flowers.reset(seed=0)
    ends = [flowers.step(flowers.action_space.sample())[2:4] for _ in range(20)]
    assert ends[-1] == (True, False), "a season ends in a terminal state"
    assert not any(any(end) for end in ends[:-1])


def test_the_svg_render_mode_draws_the_state() -> None:
    env = gymnasium.make("polab/POCanon16-v0", render_mode="svg")
    env.reset(seed=0)
    drawing = env.render()
    assert isinstance(drawing, str)
    assert "<svg" in drawing
    plain = gymnasium.make("polab/POCanon16-v0")
    plain.reset(seed=0)
    assert plain.render() is None


def test_an_unknown_id_raises_key_error_with_polab_s_suggestions() -> None:
    with pytest.raises(
        KeyError, match=r"unknown environment id `pendulum-v1`.*did you mean Pendulum-v1"
    ):
        PolabEnv("pendulum-v1")
    with pytest.raises(KeyError, match="unknown environment id `Nope-v0`"):
        polab_envs.spec("Nope-v0")
    with pytest.raises(gymnasium.error.NameNotFound):
        gymnasium.make("polab/Nope-v0")
    with pytest.raises(ValueError, match="Gymnasium environment that polab runs through"):
        PolabEnv("HalfCheetahCost-v0")


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"gravityy": 1.0}, "unknown field `gravityy`"),
        ({"gravity": "strong"}, "gravity: invalid type"),
        ({"seq_length": 0}, "seq_length must be at least 1"),
        ({"seq_length": -1}, "seq_length: invalid value"),
        ({"window": 0}, "window must be at least 1"),
        ({"window": "all"}, 'window must be an int or "seq_length"'),
        ({"gravity": object()}, "must be JSON values: object is not a JSON value"),
    ],
)
def test_bad_parameters_raise_value_error_with_polab_s_message(
    kwargs: dict[str, Any], message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        gymnasium.make("polab/Pendulum-v1", **kwargs)


def test_a_render_mode_other_than_svg_raises_value_error() -> None:
    with pytest.raises(ValueError, match=r"render_mode must be one of \['svg'\]"):
        PolabEnv("Pendulum-v1", render_mode="human")


def test_bad_actions_and_stepping_a_finished_episode_raise_with_polab_s_message() -> None:
    env = PolabEnv("POFlowers20-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action has 1 components, the environment expects 3"):
        env.step(np.zeros(1, np.float32))
    with pytest.raises(ValueError, match="action component 1 is NaN"):
        env.step(np.array([0.0, np.nan, 0.0], np.float32))
    while not any(env.step(np.zeros(3, np.float32))[2:4]):
        pass
    with pytest.raises(RuntimeError, match="call reset before step"):
        env.step(np.zeros(3, np.float32))


def test_actions_of_any_numeric_type_are_taken_as_float32() -> None:
    env = gymnasium.make("polab/Pendulum-v1")
    env.reset(seed=0)
    as_list = env.step([0.25])[0]
    env.reset(seed=0)
    as_float64 = env.step(np.array([0.25]))[0]
    assert as_list.dtype == np.float32
    assert np.array_equal(as_list, as_float64)


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_vector_environments_step_polab_ids_and_stack_their_costs(mode: str) -> None:
    envs = gymnasium.make_vec(
        "polab/POCanon16-v0", num_envs=2, vectorization_mode=mode, window="seq_length"
    )
    obs, _ = envs.reset(seed=1)
    assert obs.shape == (2, 16, 3)
    obs, rewards, _, _, info = envs.step(np.zeros((2, 1), np.float32))
    assert obs.shape == (2, 16, 3)
    assert rewards.shape == (2,)
    assert info["cost"].shape == (2,)
    envs.close()


@pytest.mark.parametrize("env_id", ["POCanon16-v0", "Pendulum-v1", "POMove2d-v0", "POFlowers40-v0"])
def test_the_heuristic_from_python_runs_the_episodes_of_polab_s_own_rollout(env_id: str) -> None:
    env = gymnasium.make(f"polab/{env_id}", window=2)
    stepped = []
    for number in range(3):
        # The first episode is seeded, the others continue its stream, as in polab's rollout.
        env.reset(seed=4 if number == 0 else None)
        ret, cost, length = 0.0, 0.0, 0
        while True:
            action = env.unwrapped.heuristic_action()  # type: ignore[attr-defined]
            _, reward, terminated, truncated, info = env.step(action)
            ret, cost, length = ret + float(reward), cost + info["cost"], length + 1
            if terminated or truncated:
                break
        stepped.append(polab_envs.Episode(ret, cost, length))
    assert polab_envs.heuristic_episodes(env_id, episodes=3, seed=4) == stepped


def test_heuristic_episodes_take_parameters_and_refuse_bad_ones() -> None:
    light = polab_envs.heuristic_episodes("Pendulum-v1", seed=0, gravity=2.0)
    assert light != polab_envs.heuristic_episodes("Pendulum-v1", seed=0)
    assert light[0].length == 200
    with pytest.raises(ValueError, match="unknown field `gravityy`"):
        polab_envs.heuristic_episodes("Pendulum-v1", gravityy=2.0)
