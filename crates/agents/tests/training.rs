//! Whole training runs, small enough for a test: reproducibility, checkpoint and resume,
//! the safety dual, and divergence handling.

use polab_agents::events::{Event, Phase};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use polab_agents::duals::SigmaPid;
use polab_agents::{
    Backend, EncoderKind, FileSink, MixOrder, PretrainMix, PretrainPolicy, RunEnd, Sink,
    TrainConfig, TrainError, Trainer, VecSink, rewind_logs,
};
use polab_envs::{
    BoxSpace, Controller, Env, EnvSpec, Kind, Model, NativeEnv, Outcome, Params, Registry, Window,
};

fn tiny(env: &str, kind: EncoderKind) -> TrainConfig {
    let mut config = TrainConfig {
        env: env.into(),
        seed: 7,
        steps: 240,
        epoch_length: 80,
        pretrain_steps: 40,
        ..Default::default()
    };
    config.env_params = Params::from_iter([("max_episode_steps".to_owned(), 30.into())]);
    config.eval_episodes = 2;
    config.final_eval_episodes = 2;
    config.agent.batch_size = 16;
    config.agent.encoder.kind = kind;
    config.agent.encoder.hidden = 16;
    config.agent.encoder.layers = 1;
    config
}

fn run(config: TrainConfig, registry: &Registry) -> Vec<Event> {
    let device = Backend::Cpu.device().expect("cpu");
    let mut trainer = Trainer::new(config, registry, &device, None).expect("trainer");
    let mut sink = VecSink::default();
    trainer.run(&mut sink).expect("run");
    sink.0
}

/// The events that carry results, without wall-clock figures.
fn results(events: &[Event]) -> Vec<String> {
    events
        .iter()
        .filter_map(|e| match e {
            Event::Episode(r) => Some(format!("{r:?}")),
            Event::Epoch(r) => Some(format!(
                "{} {} {} {:?} {} {} {:?} {} {}",
                r.epoch,
                r.step,
                r.train_return,
                r.test_return,
                r.alpha,
                r.sigma,
                r.sigma_terms,
                r.q_loss,
                r.actor_loss
            )),
            _ => None,
        })
        .collect()
}

#[test]
fn the_same_seed_gives_the_same_run_and_another_seed_another() {
    let registry = Registry::standard();
    for kind in [EncoderKind::Mlp, EncoderKind::Gru, EncoderKind::Attention] {
        let a = results(&run(tiny("POPendulum-v0", kind), &registry));
        let b = results(&run(tiny("POPendulum-v0", kind), &registry));
        assert_eq!(a, b, "{kind:?}");
        let mut other = tiny("POPendulum-v0", kind);
        other.seed = 8;
        assert_ne!(a, results(&run(other, &registry)), "{kind:?}");
    }
}

#[test]
fn a_resumed_run_continues_exactly_as_if_it_had_never_stopped() {
    resumes_exactly("heuristic pre-training", |_| {});
    resumes_exactly("a PID controller", |config| {
        config.agent.sigma_pid = Some(SigmaPid {
            kp: 0.05,
            kd: 0.02,
            smoothing: 0.9,
        });
    });
    resumes_exactly("mixed experience in two buffers", |config| {
        config.pretrain_policy = PretrainPolicy::Mixed;
        config.pretrain_mix = PretrainMix {
            heuristic: 0.5,
            order: MixOrder::Interleaved,
        };
        config.heuristic_episodes = 0.5;
        config.demo_share = Some(0.25);
    });
    resumes_exactly("stacked attention", |config| {
        config.agent.encoder.kind = EncoderKind::Attention;
        config.agent.encoder.blocks = 2;
        config.agent.encoder.block_width = 8;
    });
    resumes_exactly("mixed experience in one buffer", |config| {
        config.pretrain_policy = PretrainPolicy::Mixed;
        config.pretrain_mix.order = MixOrder::RandomFirst;
        config.heuristic_episodes = 0.3;
    });
}

#[test]
fn a_crash_between_the_checkpoints_renames_resumes_from_the_new_one() {
    // The swap cut off after its first rename: the new checkpoint still under its temporary
    // name, the old one moved aside (and here half removed: reading it would fail).
    resumes_exactly_after(
        "a swap cut off",
        |_| {},
        |dir| {
            std::fs::rename(dir.join("checkpoint"), dir.join("checkpoint.tmp")).expect("rename");
            let old = dir.join("checkpoint.old");
            std::fs::create_dir(&old).expect("old");
            std::fs::copy(
                dir.join("checkpoint.tmp/config.json"),
                old.join("config.json"),
            )
            .expect("copy");
        },
    );
}

/// A constrained run stopped at a checkpoint and resumed equals the run straight through:
/// heuristic pre-training, changed by `tweak` (sigma's PID controller, whose integral and
/// average are checkpointed; mixtures, whose current episode's actor and buffers are).
fn resumes_exactly(what: &str, tweak: impl Fn(&mut TrainConfig)) {
    resumes_exactly_after(what, tweak, |_| {});
}

/// As [`resumes_exactly`], with `crash` done to the run's directory before it is resumed.
fn resumes_exactly_after(
    what: &str,
    tweak: impl Fn(&mut TrainConfig),
    crash: impl Fn(&std::path::Path),
) {
    let registry = Registry::standard();
    let device = Backend::Cpu.device().expect("cpu");
    let mut config = tiny("POCanon16-v0", EncoderKind::Lstm);
    config.agent.cost_limit = Some(1.0);
    config.pretrain_policy = PretrainPolicy::Heuristic;
    config.pretrain_steps = 100; // the checkpoint at step 80 falls inside pre-training
    tweak(&mut config);
    let straight = results(&run(config.clone(), &registry));
    // The PID's terms are in every epoch's record, and only under a PID.
    let logged = straight
        .iter()
        .filter(|r| r.contains("Some(PidTerms"))
        .count();
    let epochs = straight
        .iter()
        .filter(|r| !r.starts_with("EpisodeRecord"))
        .count();
    assert_eq!(
        logged,
        if config.agent.sigma_pid.is_some() {
            epochs
        } else {
            0
        },
        "{what}: {straight:?}"
    );

    let name = what.replace(' ', "-");
    let dir = std::env::temp_dir().join(format!("polab-resume-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    // Stop after the second epoch's checkpoint, as a killed process would.
    let mut halted = config.clone();
    halted.steps = 160;
    let mut first = Trainer::new(halted, &registry, &device, Some(&dir)).expect("trainer");
    let mut sink = VecSink::default();
    first.run(&mut sink).expect("first half");
    drop(first);
    // Resume with the full budget: the checkpoint's config says 160 steps, so extend it the way
    // a user would, by editing the checkpointed config.
    let config_path = dir.join("checkpoint").join("config.json");
    let mut saved: TrainConfig =
        serde_json::from_slice(&std::fs::read(&config_path).expect("read")).expect("json");
    saved.steps = 240;
    std::fs::write(&config_path, serde_json::to_vec(&saved).expect("json")).expect("write");
    crash(&dir);
    let mut resumed = Trainer::resume(&dir, &registry, &device).expect("resume");
    assert!(!dir.join("checkpoint.old").exists(), "{what}");
    let mut rest = VecSink::default();
    resumed.run(&mut rest).expect("second half");

    // The first half up to its last epoch (its final evaluation belongs to a 160-step run),
    // then the resumed half, are the straight run.
    let last_epoch = sink
        .0
        .iter()
        .rposition(|e| matches!(e, Event::Epoch(_)))
        .expect("epochs");
    let mut joined = results(&sink.0[..=last_epoch]);
    joined.extend(results(&rest.0));
    assert_eq!(joined, straight, "{what}");
    std::fs::remove_dir_all(&dir).expect("cleanup");
}

/// Keeps the events and raises the stop flag at the first training episode's end, a second
/// after it.
struct StopAtFirstEpisode {
    stop: Arc<AtomicBool>,
    events: Vec<Event>,
}

impl Sink for StopAtFirstEpisode {
    fn emit(&mut self, event: &Event) -> std::io::Result<()> {
        if matches!(event, Event::Episode(e) if e.phase == Phase::Train) {
            std::thread::sleep(std::time::Duration::from_secs(1));
            self.stop.store(true, Ordering::Relaxed);
        }
        self.events.push(event.clone());
        Ok(())
    }
}

#[test]
fn a_run_stopped_mid_epoch_checkpoints_and_resumes_exactly() {
    let registry = Registry::standard();
    let device = Backend::Cpu.device().expect("cpu");
    let config = tiny("POCanon16-v0", EncoderKind::Mlp);
    let straight = results(&run(config.clone(), &registry));

    let dir = std::env::temp_dir().join(format!("polab-stop-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let mut first = Trainer::new(config, &registry, &device, Some(&dir)).expect("trainer");
    let mut sink = StopAtFirstEpisode {
        stop: first.stop_handle(),
        events: Vec::new(),
    };
    assert_eq!(first.run(&mut sink).expect("stops"), RunEnd::Stopped);
    assert_eq!(
        first.step(),
        30,
        "stopped after the first 30-step episode, inside epoch 0"
    );
    assert!(matches!(
        sink.events.last(),
        Some(Event::Checkpoint { step: 30 })
    ));
    drop(first);
    let mut resumed = Trainer::resume(&dir, &registry, &device).expect("resume");
    let mut rest = VecSink::default();
    assert_eq!(resumed.run(&mut rest).expect("the rest"), RunEnd::Finished);
    let mut joined = results(&sink.events);
    joined.extend(results(&rest.0));
    assert_eq!(joined, straight);
    // The epoch's rate counts its second before the stop: it was the time since the resume.
    let epoch = rest.0.iter().find_map(|e| match e {
        Event::Epoch(r) => Some(r),
        _ => None,
    });
    let seconds = epoch.map(|r| 80.0 / r.steps_per_second);
    assert!(seconds.is_some_and(|s| s >= 1.0), "{seconds:?} s");
    std::fs::remove_dir_all(&dir).expect("cleanup");
}

/// Picks the event at which a run crashes.
type Crash = fn(&Event) -> bool;

/// Writes every event to the run's files, then fails, as a crash would end the run, at the
/// first event that `crash` picks.
struct CrashAt {
    files: FileSink,
    crash: Crash,
}

impl Sink for CrashAt {
    fn emit(&mut self, event: &Event) -> std::io::Result<()> {
        self.files.emit(event)?;
        if (self.crash)(event) {
            return Err(std::io::Error::other("crashed"));
        }
        Ok(())
    }
}

#[test]
fn a_run_resumed_after_a_crash_logs_each_event_once() {
    let registry = Registry::standard();
    let device = Backend::Cpu.device().expect("cpu");
    let config = tiny("POCanon16-v0", EncoderKind::Mlp);
    let scratch = std::env::temp_dir().join(format!("polab-logs-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&scratch);
    let logs = |dir: &std::path::Path| {
        let read = |name: &str| std::fs::read_to_string(dir.join(name)).expect("log");
        // Every column of epochs.csv but the wall time and the rate.
        let epochs: Vec<String> = read("epochs.csv")
            .lines()
            .map(|row| {
                let cells: Vec<&str> = row.split(',').collect();
                [&cells[..3], &cells[5..]].concat().join(",")
            })
            .collect();
        (
            read("episodes.csv"),
            epochs,
            read("events.jsonl").lines().count(),
        )
    };
    let straight = scratch.join("straight");
    std::fs::create_dir_all(&straight).expect("dir");
    let mut trainer =
        Trainer::new(config.clone(), &registry, &device, Some(&straight)).expect("new");
    trainer
        .run(&mut FileSink::open(&straight).expect("files"))
        .expect("run");
    let (episodes, epochs, events) = logs(&straight);

    // Epochs of 80 steps, episodes of 30: one crash two episodes past the checkpoint at step
    // 160, one in the final evaluation, after the last checkpoint.
    let crashes: [(&str, Crash); 2] = [
        (
            "mid-epoch",
            |e| matches!(e, Event::Episode(r) if r.phase == Phase::Train && r.step > 200),
        ),
        (
            "in the final evaluation",
            |e| matches!(e, Event::Episode(r) if r.phase == Phase::Test && r.epoch == 3),
        ),
    ];
    for (what, crash) in crashes {
        let dir = scratch.join(what.replace(' ', "-"));
        std::fs::create_dir_all(&dir).expect("dir");
        let mut first = Trainer::new(config.clone(), &registry, &device, Some(&dir)).expect("new");
        let mut sink = CrashAt {
            files: FileSink::open(&dir).expect("files"),
            crash,
        };
        assert!(first.run(&mut sink).is_err(), "{what}");
        drop((first, sink));
        let mut resumed = Trainer::resume(&dir, &registry, &device).expect("resume");
        let kept = rewind_logs(&dir, resumed.step()).expect("rewound");
        assert_eq!(
            kept.last(),
            Some(&Event::Checkpoint {
                step: resumed.step()
            }),
            "{what}"
        );
        resumed
            .run(&mut FileSink::open(&dir).expect("files"))
            .expect("the rest");
        let (resumed_episodes, resumed_epochs, resumed_events) = logs(&dir);
        assert_eq!(resumed_episodes, episodes, "{what}");
        assert_eq!(resumed_epochs, epochs, "{what}");
        assert_eq!(
            resumed_events,
            events + 1,
            "{what}: one more start, the resumption's"
        );
    }
    std::fs::remove_dir_all(&scratch).expect("cleanup");
}

#[test]
fn the_training_return_after_pre_training_leaves_out_exactly_the_pre_training_episodes() {
    let registry = Registry::standard();
    // Episodes of 30 steps and 60 steps of pre-training: the first two episodes are the
    // pre-training's, every later one the agent's.
    let mut config = tiny("POCanon16-v0", EncoderKind::Mlp);
    config.pretrain_steps = 60;
    let events = run(config, &registry);
    let train: Vec<_> = events
        .iter()
        .filter_map(|e| match e {
            Event::Episode(r) if r.phase == Phase::Train => Some(*r),
            _ => None,
        })
        .collect();
    assert_eq!(
        train
            .iter()
            .map(|r| (r.step, r.length))
            .take(3)
            .collect::<Vec<_>>(),
        [(30, 30), (60, 30), (90, 30)]
    );
    let agents = &train[2..];
    let mean = |f: fn(&polab_agents::events::EpisodeRecord) -> f64| {
        agents.iter().map(f).sum::<f64>() / agents.len() as f64
    };
    let Some(Event::Finished {
        train_return,
        train_cost,
        ..
    }) = events.last()
    else {
        panic!("the run ends with its final figures");
    };
    assert!((train_return - mean(|r| r.ret)).abs() < 1e-9);
    assert!((train_cost - mean(|r| r.cost)).abs() < 1e-9);
}

#[test]
fn unconstrained_training_has_no_cost_critics_and_sigma_stays_zero() {
    let registry = Registry::standard();
    let events = run(tiny("POPendulumCost-v0", EncoderKind::Mlp), &registry);
    let Some(Event::Started { params, .. }) = events.first() else {
        panic!("no start event")
    };
    assert_eq!(params.cost_critics, 0);
    assert!(params.critics > 0 && params.actor > 0);
    assert!(
        events
            .iter()
            .all(|e| !matches!(e, Event::Epoch(r) if r.sigma != 0.0))
    );
}

/// A one-step-a-second world where every action costs 1: the cost critic's estimate soon
/// exceeds any small limit. Its reward is `reward` less `action_penalty` times the action's
/// size, so that with a penalty an episode's return is `reward` per step exactly when the
/// heuristic (which stands still) acted it.
#[derive(Debug)]
struct AlwaysCosts {
    reward: f64,
    action_penalty: f64,
}

impl Model for AlwaysCosts {
    fn observation_space(&self) -> BoxSpace {
        BoxSpace::uniform(1, -1.0, 1.0)
    }
    fn action_dim(&self) -> usize {
        1
    }
    fn reset(&mut self, _rng: &mut polab_envs::EnvRng, obs: &mut [f32]) {
        obs[0] = 0.0;
    }
    fn step(&mut self, action: &[f32], _rng: &mut polab_envs::EnvRng, obs: &mut [f32]) -> Outcome {
        obs[0] = action[0];
        Outcome {
            reward: self.reward - self.action_penalty * f64::from(action[0].abs()),
            cost: 1.0,
            terminated: false,
        }
    }
    fn render_svg(&self) -> String {
        String::new()
    }
    fn heuristic(&self) -> Box<dyn Controller> {
        Box::new(Still)
    }
}

struct Still;

impl Controller for Still {
    fn act(&mut self, _window: &Window, action: &mut [f32]) {
        action[0] = 0.0;
    }
}

#[derive(Debug, Default, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
struct CostParams {
    reward: f64,
    action_penalty: f64,
}

fn cost_registry() -> Registry {
    let mut registry = Registry::standard();
    registry.register_kind(Kind::new(
        "always-costs",
        "every step costs 1",
        |spec: &EnvSpec, p: CostParams| {
            Ok(Box::new(NativeEnv::new(
                AlwaysCosts {
                    reward: p.reward,
                    action_penalty: p.action_penalty,
                },
                spec.max_episode_steps,
            )) as Box<dyn Env>)
        },
    ));
    for (id, param) in [
        ("Costly-v0", None),
        ("Stillness-v0", Some(("action_penalty", 1.0))),
        ("Exploding-v0", Some(("reward", 3e38))),
    ] {
        let mut spec = EnvSpec::new(id, "always-costs", 2).max_episode_steps(30);
        if let Some((name, value)) = param {
            spec = spec.param(name, value);
        }
        registry.register(spec).expect("register");
    }
    registry
}

#[test]
fn sigma_rises_while_the_cost_estimate_exceeds_the_limit() {
    let registry = cost_registry();
    let mut config = tiny("Costly-v0", EncoderKind::Mlp);
    config.agent.cost_limit = Some(0.5);
    config.agent.sigma_learning_rate = 0.01;
    let sigmas: Vec<f64> = run(config, &registry)
        .iter()
        .filter_map(|e| {
            if let Event::Epoch(r) = e {
                Some(r.sigma)
            } else {
                None
            }
        })
        .collect();
    assert!(sigmas.windows(2).all(|w| w[1] >= w[0]), "{sigmas:?}");
    assert!(sigmas.last().copied().unwrap_or(0.0) > 0.0, "{sigmas:?}");
}

#[test]
fn a_non_finite_loss_stops_the_run_with_a_clear_error_and_keeps_the_last_checkpoint() {
    let registry = cost_registry();
    let device = Backend::Cpu.device().expect("cpu");
    let mut config = tiny("Exploding-v0", EncoderKind::Mlp);
    // Pre-training fills an epoch and checkpoints before the first update meets the
    // overflowing rewards.
    config.pretrain_steps = 80;
    let dir = std::env::temp_dir().join(format!("polab-diverge-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let mut trainer = Trainer::new(config, &registry, &device, Some(&dir)).expect("trainer");
    let mut sink = VecSink::default();
    let error = trainer.run(&mut sink).expect_err("the loss overflows");
    assert!(matches!(error, TrainError::Diverged(_)), "{error}");
    assert!(error.to_string().contains("not finite"), "{error}");
    assert!(dir.join("checkpoint").join("actor.bpk").exists());
    let resumed = Trainer::resume(&dir, &registry, &device).expect("the kept checkpoint loads");
    assert_eq!(resumed.step(), 80);
    assert!(
        sink.0
            .iter()
            .any(|e| matches!(e, Event::Episode(r) if r.phase == Phase::Train))
    );
    std::fs::remove_dir_all(&dir).expect("cleanup");
}

#[test]
fn invalid_settings_are_refused_before_training_naming_the_setting() {
    let registry = Registry::standard();
    let device = Backend::Cpu.device().expect("cpu");
    let mut config = tiny("POPendulum-v0", EncoderKind::Mlp);
    config.agent.gamma = 1.5;
    let error = Trainer::new(config, &registry, &device, None)
        .err()
        .expect("refused");
    assert!(error.to_string().contains("gamma"), "{error}");
    for (pid, field) in [
        ((-1.0, 0.0, 0.5), "sigma_pid.kp"),
        ((0.0, f64::NAN, 0.5), "sigma_pid.kd"),
        ((0.1, 0.1, 1.0), "sigma_pid.smoothing"),
    ] {
        let mut config = tiny("POPendulum-v0", EncoderKind::Mlp);
        config.agent.sigma_pid = Some(SigmaPid {
            kp: pid.0,
            kd: pid.1,
            smoothing: pid.2,
        });
        let error = Trainer::new(config, &registry, &device, None)
            .err()
            .expect("refused");
        assert!(error.to_string().contains(field), "{error}");
    }
    type Tweak = fn(&mut TrainConfig);
    let experience: [(Tweak, &str); 4] = [
        (
            |c| c.heuristic_episodes = 1.5,
            "heuristic_episodes must lie in [0, 1]",
        ),
        (
            |c| c.pretrain_mix.heuristic = -0.1,
            "pretrain_mix.heuristic",
        ),
        (
            |c| c.demo_share = Some(0.5),
            "demo_share needs the heuristic's experience",
        ),
        (
            |c| {
                c.pretrain_policy = PretrainPolicy::Heuristic;
                c.demo_share = Some(f64::NAN);
            },
            "demo_share must lie in [0, 1]",
        ),
    ];
    for (tweak, message) in experience {
        let mut config = tiny("POPendulum-v0", EncoderKind::Mlp);
        tweak(&mut config);
        let error = Trainer::new(config, &registry, &device, None)
            .err()
            .expect("refused");
        assert!(error.to_string().contains(message), "{error}");
    }
    let unknown = Trainer::new(
        tiny("NoSuchEnv-v0", EncoderKind::Mlp),
        &registry,
        &device,
        None,
    )
    .err()
    .expect("refused");
    assert!(unknown.to_string().contains("NoSuchEnv-v0"), "{unknown}");
}

/// The training episodes' returns in order: 0 exactly for those the heuristic acted wholly
/// on Stillness-v0, below 0 for the random policy's and the agent's.
fn train_returns(events: &[Event]) -> Vec<f64> {
    events
        .iter()
        .filter_map(|e| match e {
            Event::Episode(r) if r.phase == Phase::Train => Some(r.ret),
            _ => None,
        })
        .collect()
}

#[test]
fn a_mixed_pre_training_gives_the_heuristic_its_scheduled_episodes() {
    let registry = cost_registry();
    // Pre-training of 120 steps: four 30-step episodes, the first half the heuristic's.
    let mut config = tiny("Stillness-v0", EncoderKind::Mlp);
    config.pretrain_steps = 120;
    config.pretrain_policy = PretrainPolicy::Mixed;
    config.pretrain_mix = PretrainMix {
        heuristic: 0.5,
        order: MixOrder::HeuristicFirst,
    };
    let returns = train_returns(&run(config.clone(), &registry));
    let heuristic: Vec<bool> = returns.iter().map(|&r| r == 0.0).collect();
    assert_eq!(heuristic[..4], [true, true, false, false], "{returns:?}");
    assert!(!heuristic[4..].contains(&true), "{returns:?}");
    config.pretrain_mix.order = MixOrder::RandomFirst;
    let returns = train_returns(&run(config, &registry));
    let heuristic: Vec<bool> = returns.iter().map(|&r| r == 0.0).collect();
    assert_eq!(heuristic[..4], [false, false, true, true], "{returns:?}");
}

#[test]
fn heuristic_episodes_after_pre_training_are_left_out_of_the_agents_training_return() {
    let registry = cost_registry();
    let mut config = tiny("Stillness-v0", EncoderKind::Mlp);
    config.steps = 900;
    config.epoch_length = 300;
    config.pretrain_steps = 60;
    config.heuristic_episodes = 0.5;
    config.demo_share = Some(0.5);
    let events = run(config, &registry);
    let returns = train_returns(&events);
    assert_eq!(returns.len(), 30);
    assert!(returns[..2].iter().all(|&r| r < 0.0), "random pre-training");
    let agents: Vec<f64> = returns[2..].iter().copied().filter(|&r| r < 0.0).collect();
    // 28 episodes, each the heuristic's with probability 1/2: within 3.5 standard deviations.
    let demos = 28 - agents.len();
    assert!(
        (5..=23).contains(&demos),
        "{demos} heuristic episodes: {returns:?}"
    );
    let Some(Event::Finished { train_return, .. }) = events.last() else {
        panic!("the run ends with its final figures");
    };
    let mean = agents.iter().sum::<f64>() / agents.len() as f64;
    assert!(
        (train_return - mean).abs() < 1e-9,
        "{train_return} vs {mean}"
    );
}

#[test]
fn a_checkpoint_that_lost_the_heuristics_buffer_is_refused_by_name() {
    let registry = Registry::standard();
    let device = Backend::Cpu.device().expect("cpu");
    let mut config = tiny("POCanon16-v0", EncoderKind::Mlp);
    config.steps = 160;
    config.pretrain_policy = PretrainPolicy::Mixed;
    config.demo_share = Some(0.25);
    let dir = std::env::temp_dir().join(format!("polab-demos-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let mut trainer = Trainer::new(config, &registry, &device, Some(&dir)).expect("trainer");
    trainer.run(&mut VecSink::default()).expect("run");
    drop(trainer);
    let demos = dir.join("checkpoint").join("demos.bin");
    std::fs::remove_file(&demos).expect("the checkpoint kept the heuristic's buffer");
    // Resuming from one buffer would sample every batch from it: a different run.
    let error = Trainer::resume(&dir, &registry, &device)
        .err()
        .expect("refused")
        .to_string();
    assert!(error.contains("demos.bin"), "{error}");
    std::fs::remove_dir_all(&dir).expect("cleanup");
}
