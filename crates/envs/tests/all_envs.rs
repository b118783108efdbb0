//! Properties every registered environment must have: determinism, observations inside their
//! bounds, clear errors for bad actions, and for native ones a heuristic better than chance and
//! an SVG renderer. The bridged ids (HalfCheetah) need Python with Gymnasium: see `bridge.rs`.

use polab_envs::{Env, EnvError, RandomController, Registry, Window, bridge, rollout};
use rand::{Rng, SeedableRng};

/// Runs `steps` steps of seeded random actions (resetting at episode ends) and returns every
/// observation, reward, cost and end flag as one flat record.
fn random_trajectory(
    env: &mut dyn Env,
    seed: u64,
    steps: usize,
) -> Vec<(Vec<f32>, f64, f64, bool, bool)> {
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed ^ 0x9e37);
    let dim = env.action_space().dim();
    let mut out = vec![(
        env.reset(Some(seed)).expect("reset").to_vec(),
        0.0,
        0.0,
        false,
        false,
    )];
    for _ in 0..steps {
        // Out-of-range actions on purpose: they must be clipped, not rejected.
        let action: Vec<f32> = (0..dim).map(|_| rng.random_range(-1.5..1.5)).collect();
        let step = env.step(&action).expect("step");
        let record = (
            step.obs.to_vec(),
            step.reward,
            step.cost,
            step.terminated,
            step.truncated,
        );
        let done = step.done();
        out.push(record);
        if done {
            out.push((
                env.reset(None).expect("reset").to_vec(),
                0.0,
                0.0,
                false,
                false,
            ));
        }
    }
    out
}

#[test]
fn the_same_seed_and_actions_give_bit_identical_trajectories() {
    let registry = Registry::standard();
    for spec in registry.specs() {
        let a = random_trajectory(registry.make(&spec.id).expect("make").as_mut(), 11, 3000);
        let b = random_trajectory(registry.make(&spec.id).expect("make").as_mut(), 11, 3000);
        let c = random_trajectory(registry.make(&spec.id).expect("make").as_mut(), 12, 3000);
        let bits = |t: &[(Vec<f32>, f64, f64, bool, bool)]| -> Vec<u64> {
            t.iter()
                .flat_map(|(o, r, c, te, tr)| {
                    o.iter().map(|v| u64::from(v.to_bits())).chain([
                        r.to_bits(),
                        c.to_bits(),
                        *te as u64,
                        *tr as u64,
                    ])
                })
                .collect()
        };
        assert_eq!(bits(&a), bits(&b), "{} is not deterministic", spec.id);
        assert_ne!(
            bits(&a),
            bits(&c),
            "{}: another seed gave the same trajectory",
            spec.id
        );
    }
}

#[test]
fn observations_stay_inside_their_declared_bounds_and_values_are_finite() {
    let registry = Registry::standard();
    for spec in registry.specs() {
        let mut env = registry.make(&spec.id).expect("make");
        let space = env.observation_space().clone();
        for (obs, reward, cost, _, _) in random_trajectory(env.as_mut(), 5, 20_000) {
            assert!(
                space.contains(&obs),
                "{}: {obs:?} is outside {space:?}",
                spec.id
            );
            assert!(
                reward.is_finite() && cost.is_finite(),
                "{}: reward {reward}, cost {cost}",
                spec.id
            );
            assert!(cost >= 0.0, "{}: negative cost {cost}", spec.id);
        }
    }
}

#[test]
fn the_heuristic_beats_the_random_policy_on_every_native_environment() {
    let registry = Registry::standard();
    for spec in registry.specs() {
        let mut env = registry.make(&spec.id).expect("make");
        let Some(mut heuristic) = env.heuristic() else {
            assert_eq!(spec.kind, bridge::KIND, "{} has no heuristic", spec.id);
            continue;
        };
        let mean = |episodes: Vec<rollout::Episode>| {
            rollout::Summary::of(episodes.iter().map(|e| e.ret))
                .expect("episodes")
                .mean
        };
        let smart = mean(
            rollout::run_episodes(env.as_mut(), heuristic.as_mut(), spec.seq_length, 100, 1)
                .expect("run"),
        );
        let random = mean(
            rollout::run_episodes(
                env.as_mut(),
                &mut RandomController::new(1),
                spec.seq_length,
                100,
                1,
            )
            .expect("run"),
        );
        assert!(
            smart > random,
            "{}: heuristic {smart:.2} <= random {random:.2}",
            spec.id
        );
    }
}

#[test]
fn bad_actions_are_errors_and_leave_the_episode_untouched() {
    let registry = Registry::standard();
    for spec in registry.specs() {
        let mut env = registry.make(&spec.id).expect("make");
        let dim = env.action_space().dim();
        assert!(
            matches!(env.step(&vec![0.0; dim]), Err(EnvError::NeedsReset)),
            "{}",
            spec.id
        );
        env.reset(Some(3)).expect("reset");
        assert!(
            matches!(
                env.step(&vec![0.0; dim + 1]),
                Err(EnvError::ActionSize { .. })
            ),
            "{}",
            spec.id
        );
        let mut nan = vec![0.0; dim];
        nan[dim - 1] = f32::NAN;
        assert!(
            matches!(env.step(&nan), Err(EnvError::NonFiniteAction { .. })),
            "{}",
            spec.id
        );
        assert!(
            matches!(
                env.step(&vec![f32::INFINITY; dim]),
                Err(EnvError::NonFiniteAction { .. })
            ),
            "{}",
            spec.id
        );
        // The rejected actions did not advance the episode: it replays like a fresh one.
        let after_errors = env.step(&vec![0.5; dim]).expect("step").obs.to_vec();
        let mut fresh = registry.make(&spec.id).expect("make");
        fresh.reset(Some(3)).expect("reset");
        assert_eq!(
            after_errors,
            fresh.step(&vec![0.5; dim]).expect("step").obs,
            "{}",
            spec.id
        );
    }
}

#[test]
fn every_native_environment_renders_an_svg_document_and_bridged_ones_say_they_cannot() {
    let registry = Registry::standard();
    for spec in registry.specs() {
        let mut env = registry.make(&spec.id).expect("make");
        env.reset(Some(0)).expect("reset");
        if spec.kind == bridge::KIND {
            assert!(
                matches!(env.render_svg(), Err(EnvError::Unsupported(_))),
                "{}",
                spec.id
            );
            continue;
        }
        let svg = env.render_svg().expect("render");
        assert!(
            svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"),
            "{}: {svg}",
            spec.id
        );
    }
}

#[test]
fn the_time_limit_truncates_and_then_step_needs_a_reset() {
    let registry = Registry::standard();
    let mut env = registry.make("Pendulum-v1").expect("make");
    env.reset(Some(0)).expect("reset");
    for t in 1..=200 {
        let step = env.step(&[0.0]).expect("step");
        assert_eq!(step.truncated, t == 200);
        assert!(!step.terminated);
    }
    assert!(matches!(env.step(&[0.0]), Err(EnvError::NeedsReset)));
}

#[test]
fn a_window_built_from_an_episode_is_zero_padded_then_slides() {
    let registry = Registry::standard();
    let mut env = registry.make("POPendulum-v0").expect("make");
    let mut window = Window::new(4, 3);
    window.reset(env.reset(Some(2)).expect("reset"));
    let first = window.latest().to_vec();
    assert_eq!(&window.as_slice()[..9], &[0.0; 9]);
    for _ in 0..5 {
        window.push(env.step(&[0.3]).expect("step").obs);
    }
    assert_eq!(window.filled(), 4);
    assert!(
        !window.as_slice().windows(3).any(|w| w == first.as_slice()),
        "the first frame slid out"
    );
}
