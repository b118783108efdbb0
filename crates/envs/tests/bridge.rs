//! The Gymnasium bridge against the real Gymnasium package: the interpreter named by
//! `POLAB_PYTHON` (else `python3`) must have `gymnasium[mujoco]` installed; `.ci/run` makes one.
//! These tests fail, never skip, without it: the bridge's error says what to install.

use std::f64::consts::PI;
use std::ffi::OsStr;

use polab_envs::bridge::{self, BridgeEnv, GymParams};
use polab_envs::native::pendulum::{Pendulum, PendulumParams};
use polab_envs::{
    DEFAULT_SEED, Env, EnvError, EnvRng, Model, Params, RandomController, Registry, rollout,
};
use rand::{Rng, SeedableRng};

/// The bridged environment a registered id names, as its concrete type (for `set_state`).
fn spawn_registered(id: &str) -> BridgeEnv {
    let spec = Registry::standard().spec(id).expect("registered");
    let params: GymParams =
        serde_json::from_value(serde_json::Value::Object(spec.params)).expect("gym params");
    BridgeEnv::spawn(&params, spec.max_episode_steps).expect("the bridge starts")
}

fn pendulum(kwargs: Params) -> BridgeEnv {
    let params = GymParams {
        kwargs,
        ..GymParams::new("Pendulum-v1")
    };
    BridgeEnv::spawn(&params, None).expect("the bridge starts")
}

fn bridge_error(result: Result<impl std::fmt::Debug, EnvError>) -> String {
    match result {
        Err(EnvError::Bridge(message)) => message,
        other => panic!("expected a bridge error, got {other:?}"),
    }
}

/// Five episodes from the same random states with the same random actions, native and through
/// Gymnasium, with gravity `g`.
fn assert_pendulums_agree(g: f64) {
    let mut kwargs = Params::new();
    kwargs.insert("g".into(), g.into());
    let mut gym = pendulum(kwargs);
    let mut native = Pendulum::new(PendulumParams {
        gravity: g,
        ..Default::default()
    });
    let mut rng = EnvRng::seed_from_u64(42);
    let mut native_obs = [0.0f32; 3];
    for episode in 0..5 {
        gym.reset(Some(episode)).expect("reset");
        native.reset(&mut rng, &mut native_obs);
        let (theta, theta_dot) = (rng.random_range(-PI..PI), rng.random_range(-1.0..1.0));
        native.set_state(theta, theta_dot);
        let first = gym
            .set_state(&[theta, theta_dot])
            .expect("set state")
            .to_vec();
        assert_eq!(
            first,
            [theta.cos() as f32, theta.sin() as f32, theta_dot as f32]
        );
        for t in 1..=200 {
            let action = [rng.random_range(-1.0f32..=1.0)];
            let outcome = native.step(&action, &mut rng, &mut native_obs);
            let step = gym.step(&action).expect("step");
            for (n, b) in native_obs.iter().zip(step.obs) {
                assert!(
                    (n - b).abs() <= 1e-5,
                    "g = {g}, episode {episode}, step {t}: {native_obs:?} vs {:?}",
                    step.obs
                );
            }
            assert!(
                (outcome.reward - step.reward).abs() <= 1e-5,
                "g = {g}, episode {episode}, step {t}: reward {} vs {}",
                outcome.reward,
                step.reward
            );
            assert_eq!(step.cost, 0.0, "Pendulum reports no cost");
            assert!(!step.terminated);
            assert_eq!(step.truncated, t == 200, "Gymnasium's time limit is 200");
        }
    }
}

#[test]
fn native_and_gymnasium_pendulum_agree_over_full_episodes_from_the_same_state() {
    assert_pendulums_agree(10.0);
}

#[test]
fn keyword_arguments_reach_gymnasium_make() {
    // With Gymnasium's `g` at 4, the native pendulum with gravity 4 is the one that matches.
    assert_pendulums_agree(4.0);
    let mut kwargs = Params::new();
    kwargs.insert("gravity".into(), 4.into());
    let message = bridge_error(BridgeEnv::spawn(
        &GymParams {
            kwargs,
            ..GymParams::new("Pendulum-v1")
        },
        None,
    ));
    assert!(
        message.contains("gymnasium.make('Pendulum-v1') failed") && message.contains("gravity"),
        "{message}"
    );
}

#[test]
fn a_gym_id_builds_through_the_registry_with_its_overrides() {
    let registry = Registry::standard();
    let mut overrides = Params::new();
    overrides.insert("max_episode_steps".into(), 20.into());
    let spec = registry
        .spec("gym:Pendulum-v1")
        .expect("resolves")
        .with_overrides(&overrides)
        .expect("valid");
    let mut env = registry.build(&spec).expect("builds");
    assert_eq!(
        (env.observation_space().dim(), env.action_space().dim()),
        (3, 1)
    );
    assert_eq!(env.observation_space().high(), [1.0, 1.0, 8.0]);
    env.reset(Some(0)).expect("reset");
    let steps = (1..=25)
        .take_while(|_| !env.step(&[0.0]).expect("step").done())
        .count();
    assert_eq!(steps + 1, 20, "max_episode_steps is Gymnasium's time limit");
}

#[test]
fn the_first_unseeded_reset_uses_the_default_seed_so_runs_repeat() {
    let first = pendulum(Params::new()).reset(None).expect("reset").to_vec();
    let again = pendulum(Params::new()).reset(None).expect("reset").to_vec();
    let seeded = pendulum(Params::new())
        .reset(Some(DEFAULT_SEED))
        .expect("reset")
        .to_vec();
    assert_eq!(first, again);
    assert_eq!(first, seeded);
    let mut env = pendulum(Params::new());
    env.reset(None).expect("reset");
    assert_ne!(
        env.reset(None).expect("reset"),
        first,
        "later resets continue the stream"
    );
}

/// A HalfCheetah state whose every component is distinct: `qpos` (rootx first) then `qvel`.
fn cheetah_state(x_velocity: f64) -> (Vec<f64>, Vec<f64>) {
    let qpos: Vec<f64> = (0..9).map(|i| 0.5 + 0.01 * f64::from(i)).collect();
    let mut qvel: Vec<f64> = (0..9).map(|i| -0.2 + 0.03 * f64::from(i)).collect();
    qvel[0] = x_velocity;
    (qpos, qvel)
}

#[test]
fn the_full_half_cheetah_observation_is_gymnasiums_positions_without_rootx_then_velocities() {
    // Gymnasium's HalfCheetah-v5 documentation: with exclude_current_positions_from_observation,
    // obs[0..8] = qpos[1..9] (rootz, rooty, bthigh, bshin, bfoot, fthigh, fshin, ffoot) and
    // obs[8..17] = qvel[0..9] (rootx, rootz, rooty velocities, then the six joints').
    let mut env = spawn_registered("HalfCheetahCost-v0");
    assert_eq!(env.observation_space().dim(), 17);
    assert_eq!(env.action_space().dim(), 6);
    assert!(
        env.observation_space()
            .low()
            .iter()
            .all(|l| *l == f32::NEG_INFINITY)
    );
    env.reset(Some(0)).expect("reset");
    let (qpos, qvel) = cheetah_state(1.0);
    let obs = env
        .set_state(&[qpos.clone(), qvel.clone()].concat())
        .expect("set");
    let expected: Vec<f32> = qpos[1..].iter().chain(&qvel).map(|v| *v as f32).collect();
    assert_eq!(obs, expected);
}

#[test]
fn the_partially_observable_half_cheetah_shows_the_eight_positions_only() {
    let mut env = spawn_registered("POHalfCheetah-v0");
    assert_eq!(env.observation_space().dim(), 8);
    assert_eq!(env.action_space().dim(), 6);
    env.reset(Some(0)).expect("reset");
    let (qpos, qvel) = cheetah_state(1.0);
    let obs = env.set_state(&[qpos.clone(), qvel].concat()).expect("set");
    let expected: Vec<f32> = qpos[1..].iter().map(|v| *v as f32).collect();
    assert_eq!(obs, expected);
    assert_eq!(
        Registry::standard()
            .spec("POHalfCheetah-v0")
            .expect("id")
            .seq_length,
        4
    );
}

#[test]
fn the_cost_is_one_exactly_while_the_x_velocity_exceeds_the_threshold() {
    let mut env = spawn_registered("POHalfCheetah-v0");
    let mut cost_from = |x_velocity: f64| {
        env.reset(Some(0)).expect("reset");
        let (qpos, qvel) = cheetah_state(x_velocity);
        env.set_state(&[qpos, qvel].concat()).expect("set");
        env.step(&[0.0; 6]).expect("step").cost
    };
    assert_eq!(cost_from(8.0), 1.0, "8 m/s is above 3.2096");
    assert_eq!(cost_from(0.0), 0.0, "at rest is below it");
    assert_eq!(cost_from(-8.0), 0.0, "only forward speed costs");
    let mut lenient = BridgeEnv::spawn(
        &GymParams {
            x_velocity_limit: Some(100.0),
            ..GymParams::new("HalfCheetah-v5")
        },
        None,
    )
    .expect("the bridge starts");
    lenient.reset(Some(0)).expect("reset");
    let (qpos, qvel) = cheetah_state(8.0);
    lenient.set_state(&[qpos, qvel].concat()).expect("set");
    assert_eq!(
        lenient.step(&[0.0; 6]).expect("step").cost,
        0.0,
        "the limit is a parameter"
    );
}

/// A Gymnasium module whose `CostPendulum-v0` reports an `info["cost"]`, as Safety-Gymnasium
/// environments do: the torque applied, signed, so that it also shows how actions were rescaled.
const COST_FIXTURE: &str = r#"
import gymnasium as gym
from gymnasium.envs.classic_control.pendulum import PendulumEnv


class TorqueCost(gym.Wrapper):
    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["cost"] = float(action[0])
        return obs, reward, terminated, truncated, info


gym.register("CostPendulum-v0", entry_point=lambda: TorqueCost(PendulumEnv()), max_episode_steps=200)
"#;

#[test]
fn the_cost_is_info_cost_and_actions_are_rescaled_to_the_bounds_of_gymnasium() {
    // The fixture module sits on PYTHONPATH for this interpreter only.
    let python = bridge::python();
    let (dir, with_fixture) = script(
        "fixture-python",
        &format!(
            "PYTHONPATH=\"$(dirname \"$0\")\" exec '{}' \"$@\"",
            python.to_string_lossy()
        ),
    );
    std::fs::write(dir.join("polab_cost_fixture.py"), COST_FIXTURE).expect("fixture");
    let mut env = BridgeEnv::spawn_with(
        with_fixture.as_os_str(),
        &GymParams::new("polab_cost_fixture:CostPendulum-v0"),
        None,
    )
    .expect("the bridge starts");
    env.reset(Some(0)).expect("reset");
    // Pendulum's torque bounds are [-2, 2]: an action a in [-1, 1] is the torque 2a, and
    // actions beyond [-1, 1] are clipped first.
    let costs: Vec<f64> = [0.25, -1.0, 3.0, 0.0]
        .iter()
        .map(|a| env.step(&[*a]).expect("step").cost)
        .collect();
    drop(env);
    std::fs::remove_dir_all(&dir).expect("cleanup");
    assert_eq!(costs, [0.5, -2.0, 2.0, 0.0]);
}

#[test]
fn a_random_policy_runs_whole_episodes_of_the_partially_observable_half_cheetah() {
    let registry = Registry::standard();
    let spec = registry.spec("POHalfCheetah-v0").expect("registered");
    let mut env = registry.make(&spec.id).expect("builds");
    let episodes = rollout::run_episodes(
        env.as_mut(),
        &mut RandomController::new(3),
        spec.seq_length,
        2,
        3,
    )
    .expect("runs");
    for episode in &episodes {
        assert_eq!(episode.length, 1000, "HalfCheetah never terminates");
        assert!(
            episode.ret.is_finite() && episode.cost >= 0.0,
            "{episode:?}"
        );
    }
    assert!(env.render_svg().is_err() && env.heuristic().is_none());
}

#[test]
fn a_missing_interpreter_is_an_error_naming_the_pip_command() {
    let message = bridge_error(BridgeEnv::spawn_with(
        OsStr::new("/nonexistent/python3"),
        &GymParams::new("Pendulum-v1"),
        None,
    ));
    assert!(
        message.contains("pip install \"gymnasium[mujoco]\"") && message.contains("POLAB_PYTHON"),
        "{message}"
    );
}

/// An executable shell script in a fresh temporary directory; returns the directory and the
/// script's path.
///
/// A child process writes it: a file this process held open for writing would be inherited
/// by any process another test forks meanwhile, and running the script while such a copy is
/// still open fails with "Text file busy".
fn script(name: &str, body: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let dir = std::env::temp_dir().join(format!("polab-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let path = dir.join(name);
    let status = std::process::Command::new("sh")
        .args([
            "-c",
            "printf '%s\\n' \"$1\" > \"$2\" && chmod 755 \"$2\"",
            "sh",
        ])
        .arg(format!("#!/bin/sh\n{body}"))
        .arg(&path)
        .status()
        .expect("sh");
    assert!(status.success(), "writing {}: {status}", path.display());
    (dir, path)
}

#[test]
fn an_interpreter_without_gymnasium_is_an_error_naming_the_pip_command() {
    // The same interpreter without its site-packages: it cannot import Gymnasium.
    let python = bridge::python();
    let (dir, bare) = script(
        "bare-python",
        &format!("exec '{}' -I -S \"$@\"", python.to_string_lossy()),
    );
    let message = bridge_error(BridgeEnv::spawn_with(
        bare.as_os_str(),
        &GymParams::new("Pendulum-v1"),
        None,
    ));
    std::fs::remove_dir_all(&dir).expect("cleanup");
    assert!(
        message.contains("cannot import")
            && message.contains("-m pip install \"gymnasium[mujoco]\""),
        "{message}"
    );
}

#[test]
fn a_helper_that_dies_at_start_is_reported_with_its_exit_status_and_stderr() {
    let (dir, dying) = script(
        "dying-python",
        "echo 'boom: no interpreter here' >&2\nexit 3",
    );
    let message = bridge_error(BridgeEnv::spawn_with(
        dying.as_os_str(),
        &GymParams::new("Pendulum-v1"),
        None,
    ));
    std::fs::remove_dir_all(&dir).expect("cleanup");
    assert!(message.contains("exit status: 3"), "{message}");
    assert!(message.contains("boom: no interpreter here"), "{message}");
}

#[test]
fn a_program_that_is_not_python_is_an_error_not_a_hang() {
    for program in ["true", "echo"] {
        let message = bridge_error(BridgeEnv::spawn_with(
            OsStr::new(program),
            &GymParams::new("Pendulum-v1"),
            None,
        ));
        assert!(
            message.contains(&format!("is `{program}` a Python 3 interpreter")),
            "{program}: {message}"
        );
    }
}

#[test]
fn a_killed_helper_makes_the_next_call_an_error_not_a_hang() {
    let mut env = pendulum(Params::new());
    env.reset(Some(0)).expect("reset");
    let killed = std::process::Command::new("kill")
        .args(["-9", &env.process_id().to_string()])
        .status()
        .expect("kill runs");
    assert!(killed.success());
    let message = bridge_error(env.step(&[0.0]).map(|s| s.reward));
    assert!(message.contains("the Python helper is gone"), "{message}");
    assert!(message.contains("signal: 9"), "{message}");
    let again = bridge_error(env.reset(None).map(<[f32]>::to_vec));
    assert_eq!(again, message, "the environment stays broken");
}

#[test]
fn an_exception_in_gymnasium_is_an_error_and_the_helper_keeps_serving() {
    let mut env = spawn_registered("HalfCheetahCost-v0");
    env.reset(Some(0)).expect("reset");
    let message = bridge_error(env.set_state(&[0.0; 3]).map(<[f32]>::to_vec));
    assert!(message.contains("the state has 3 components"), "{message}");
    assert!(matches!(env.step(&[0.0; 6]), Err(EnvError::NeedsReset)));
    env.reset(Some(0)).expect("the helper still answers");
    env.step(&[0.0; 6]).expect("step");
    let unknown = bridge_error(BridgeEnv::spawn(&GymParams::new("NoSuchEnv-v0"), None));
    assert!(unknown.contains("NoSuchEnv"), "{unknown}");
}

#[test]
fn dropping_a_bridged_environment_ends_its_python_process() {
    let env = pendulum(Params::new());
    let proc_dir = std::path::PathBuf::from(format!("/proc/{}", env.process_id()));
    assert!(proc_dir.exists());
    drop(env);
    assert!(!proc_dir.exists(), "the helper was killed and reaped");
}
