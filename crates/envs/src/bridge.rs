//! The Gymnasium bridge: any Gymnasium environment with Box spaces as a polab [`Env`], run in a
//! Python subprocess.
//!
//! Ids with the `gym:` prefix resolve to the `gym` kind without registration:
//! `gym:HalfCheetah-v5` is `gymnasium.make("HalfCheetah-v5")`, and keyword arguments go in the
//! `kwargs` parameter (`--param kwargs='{"ctrl_cost_weight": 0.2}'`). Two wrappers of the thesis
//! (section 6.3.2) are registered as ids of that kind: `HalfCheetahCost-v0` and `POHalfCheetah-v0`.
//!
//! ```no_run
//! use polab_envs::{Registry, Params};
//!
//! let registry = Registry::standard();
//! let mut kwargs = Params::new();
//! kwargs.insert("ctrl_cost_weight".into(), 0.2.into());
//! let mut overrides = Params::new();
//! overrides.insert("kwargs".into(), kwargs.into());
//! let spec = registry.spec("gym:HalfCheetah-v5")?.with_overrides(&overrides)?;
//! let mut env = registry.build(&spec)?; // starts Python: needs `pip install "gymnasium[mujoco]"`
//! env.reset(Some(0))?;
//! let step = env.step(&[0.0; 6])?;
//! assert_eq!(step.obs.len(), 17);
//! # Ok::<(), polab_envs::EnvError>(())
//! ```
//!
//! # The subprocess
//! polab runs `$POLAB_PYTHON` (else `python3`) with the helper `python/polab_bridge.py`, which is
//! compiled into polab and passed with `-c`, so an installed binary needs only an interpreter
//! with Gymnasium (`pip install "gymnasium[mujoco]"`). The helper exits when its stdin closes,
//! so it ends with polab even when polab is killed; dropping a [`BridgeEnv`] kills and reaps it.
//! Its stderr is kept (the last few KiB) and quoted in the error when it fails; a helper that
//! exits or crashes makes every later call an [`EnvError::Bridge`], never a hang or a panic.
//!
//! # Protocol
//! The configuration (Gymnasium id, kwargs, time limit, kept observation components, velocity
//! limit) is the helper's one command-line argument, as JSON. After that, both directions carry
//! frames: a `u32` little-endian payload length, then the payload, whose first byte names the
//! message; numbers are little-endian and no text is parsed per step. The helper speaks first:
//! `H` once the environment is made, or `E` when Python lacks Gymnasium or `gymnasium.make`
//! fails. Then each request gets one reply. An `E` reply to a request (an exception in the
//! environment) ends the episode; the helper keeps serving, and `reset` starts a new one.
//!
//! | from   | byte | after it                                                          |
//! |--------|------|-------------------------------------------------------------------|
//! | helper | `H`  | hello: `u32` obs dim, `u32` action dim, `f64` obs lows, `f64` highs |
//! | polab  | `R`  | reset: `u8` has seed, `u64` seed                                  |
//! | polab  | `S`  | step: `f32` action, each component in `[-1, 1]`                   |
//! | polab  | `X`  | set state: `f64` components (Pendulum: `th, thdot`; MuJoCo: `qpos, qvel`) |
//! | helper | `O`  | observation (answers `R` and `X`): `f32` components               |
//! | helper | `T`  | step result: `f64` reward, `f64` cost, `u8` terminated, `u8` truncated, `f32` obs |
//! | helper | `E`  | error (answers any request): UTF-8 text                           |
//!
//! # Spaces, actions and cost
//! Observations are flattened; their `f64` bounds become `f32` by rounding to nearest, which is
//! monotone, so an observation inside Gymnasium's bounds stays inside polab's; infinite bounds
//! stay infinite (`BoxSpace::contains` holds for every finite value). Observations are clipped
//! into the declared bounds, since Gymnasium does not enforce them and polab promises they hold.
//! Actions are checked and clipped to `[-1, 1]` as for native environments, then rescaled to the
//! environment's (finite) bounds: `low + (a + 1) (high - low) / 2`. The cost is
//! `info["cost"]` where the environment reports it (Safety-Gymnasium's convention), else 0;
//! with `x_velocity_limit` set it is 1 for every step whose `info["x_velocity"]` exceeds it.
//! Truncation is Gymnasium's: its registered time limit, or `max_episode_steps` when the spec
//! sets one (passed to `gymnasium.make`).

use std::cmp::Ordering;
use std::collections::VecDeque;
use std::ffi::{OsStr, OsString};
use std::io::{BufReader, ErrorKind, Read, Write};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::controller::Controller;
use crate::env::{DEFAULT_SEED, Env, Step, check_action};
use crate::error::{EnvError, ParamError};
use crate::kind::Kind;
use crate::space::BoxSpace;
use crate::spec::{EnvSpec, Params};

/// The prefix of ids that name a Gymnasium environment directly, such as `gym:Pendulum-v1`.
pub const PREFIX: &str = "gym:";

/// The name of the bridge's kind.
pub const KIND: &str = "gym";

/// The environment variable naming the Python interpreter; `python3` when unset.
pub const PYTHON_VAR: &str = "POLAB_PYTHON";

/// Safety-Gymnasium's velocity threshold for `SafetyHalfCheetahVelocity-v1` (m/s), so that costs
/// compare with published safe-RL results.
pub const HALF_CHEETAH_VELOCITY_LIMIT: f64 = 3.2096;

const HELPER: &str = include_str!("../python/polab_bridge.py");
const PIP: &str = "pip install \"gymnasium[mujoco]\"";
/// No reply is larger than a few observations; a longer length means the peer is not the helper.
const MAX_FRAME: usize = 64 << 20;
/// How much of the helper's stderr is kept for error messages.
const STDERR_TAIL: usize = 4096;

/// Parameters of the `gym` kind.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GymParams {
    /// The id passed to `gymnasium.make`, such as `HalfCheetah-v5`.
    pub id: String,
    /// Keyword arguments of `gymnasium.make`, such as `{"ctrl_cost_weight": 0.2}`.
    pub kwargs: Params,
    /// The components of the flattened Gymnasium observation that polab sees, in this order;
    /// `None` keeps them all.
    pub keep: Option<Vec<usize>>,
    /// Cost 1 for every step whose `info["x_velocity"]` exceeds this many m/s; `None` takes the
    /// cost from `info["cost"]` (0 where absent).
    pub x_velocity_limit: Option<f64>,
}

impl GymParams {
    /// Parameters for `gymnasium.make(id)` without keyword arguments.
    pub fn new(id: impl Into<String>) -> Self {
        Self {
            id: id.into(),
            ..Self::default()
        }
    }

    fn check(&self) -> Result<(), ParamError> {
        if self.id.is_empty() {
            return Err(ParamError::invalid(
                "id",
                "must name a Gymnasium environment, such as \"Pendulum-v1\"",
            ));
        }
        if self.keep.as_ref().is_some_and(Vec::is_empty) {
            return Err(ParamError::invalid(
                "keep",
                "must list at least one observation component",
            ));
        }
        if let Some(limit) = self.x_velocity_limit
            && !limit.is_finite()
        {
            return Err(ParamError::invalid(
                "x_velocity_limit",
                format!("must be a number, got {limit}"),
            ));
        }
        Ok(())
    }
}

/// The interpreter the bridge runs: `$POLAB_PYTHON` (an empty value counts as unset), else
/// `python3`.
pub fn python() -> OsString {
    std::env::var_os(PYTHON_VAR)
        .filter(|python| !python.is_empty())
        .unwrap_or_else(|| "python3".into())
}

/// A Gymnasium environment in a Python subprocess.
#[derive(Debug)]
pub struct BridgeEnv {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
    stderr: Arc<Mutex<VecDeque<u8>>>,
    /// The thread filling `stderr`; it ends when the helper's stderr closes.
    stderr_reader: JoinHandle<()>,
    name: String,
    observation_space: BoxSpace,
    action_space: BoxSpace,
    obs: Vec<f32>,
    clipped: Vec<f32>,
    request: Vec<u8>,
    reply: Vec<u8>,
    seeded: bool,
    running: bool,
    /// Why the helper can no longer answer, once it exited or broke the protocol.
    broken: Option<String>,
}

impl BridgeEnv {
    /// Starts the environment in the interpreter named by [`python`]; episodes are truncated
    /// after `max_episode_steps` steps when it is `Some`, else at Gymnasium's registered limit.
    pub fn spawn(params: &GymParams, max_episode_steps: Option<usize>) -> Result<Self, EnvError> {
        Self::spawn_with(&python(), params, max_episode_steps)
    }

    /// [`BridgeEnv::spawn`] with the interpreter given.
    pub fn spawn_with(
        python: &OsStr,
        params: &GymParams,
        max_episode_steps: Option<usize>,
    ) -> Result<Self, EnvError> {
        params.check().map_err(|error| EnvError::InvalidParams {
            id: format!("{PREFIX}{}", params.id),
            error,
        })?;
        let config = serde_json::json!({
            "id": params.id,
            "kwargs": params.kwargs,
            "keep": params.keep,
            "x_velocity_limit": params.x_velocity_limit,
            "max_episode_steps": max_episode_steps,
        });
        let shown = python.to_string_lossy();
        let mut child = Command::new(python)
            .arg("-c")
            .arg(HELPER)
            .arg(config.to_string())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| {
                let hint = if e.kind() == ErrorKind::NotFound {
                    format!(
                        "install Python 3 and run `{PIP}`, or set {PYTHON_VAR} to an \
                         interpreter that has Gymnasium"
                    )
                } else {
                    format!("set {PYTHON_VAR} to a Python 3 interpreter with `{PIP}` done")
                };
                EnvError::Bridge(format!("cannot start Python `{shown}`: {e}; {hint}"))
            })?;
        let (Some(stdin), Some(stdout), Some(stderr)) =
            (child.stdin.take(), child.stdout.take(), child.stderr.take())
        else {
            unreachable!("all three streams were requested as pipes");
        };
        let tail = Arc::new(Mutex::new(VecDeque::new()));
        let stderr_reader = drain_into(stderr, Arc::clone(&tail));
        let mut env = Self {
            child,
            stdin,
            stdout: BufReader::new(stdout),
            stderr: tail,
            stderr_reader,
            name: format!("{PREFIX}{}", params.id),
            observation_space: BoxSpace::uniform(0, 0.0, 0.0),
            action_space: BoxSpace::uniform(0, -1.0, 1.0),
            obs: Vec::new(),
            clipped: Vec::new(),
            request: Vec::new(),
            reply: Vec::new(),
            seeded: false,
            running: false,
            broken: None,
        };
        env.hello().map_err(|e| match e {
            // Whatever answered is not the helper (or it died at once): say what to check.
            EnvError::Bridge(message) if env.broken.is_some() => EnvError::Bridge(format!(
                "{message}; is `{shown}` a Python 3 interpreter with `{PIP}` done?"
            )),
            e => e,
        })?;
        Ok(env)
    }

    /// Sets the simulator's state and returns the observation of it; the episode goes on from
    /// there. The layout is the environment's own: `[th, thdot]` for Pendulum (its `state`),
    /// `qpos` then `qvel` for MuJoCo environments (their `set_state`). Used to start native and
    /// bridged environments from the same state.
    pub fn set_state(&mut self, state: &[f64]) -> Result<&[f32], EnvError> {
        if !self.running {
            return Err(EnvError::NeedsReset);
        }
        self.begin(b'X');
        for v in state {
            self.request.extend_from_slice(&v.to_le_bytes());
        }
        self.exchange(b'O', 1 + 4 * self.obs.len())?;
        self.read_obs(1);
        Ok(&self.obs)
    }

    /// The helper's process id, to watch or signal it from outside.
    pub fn process_id(&self) -> u32 {
        self.child.id()
    }

    fn hello(&mut self) -> Result<(), EnvError> {
        self.receive()?;
        self.expect(b'H', None)?;
        let dims = |at: usize, reply: &[u8]| -> usize {
            u32::from_le_bytes([reply[at], reply[at + 1], reply[at + 2], reply[at + 3]]) as usize
        };
        if self.reply.len() < 9 {
            return Err(self.protocol_error("a short hello"));
        }
        let (obs_dim, act_dim) = (dims(1, &self.reply), dims(5, &self.reply));
        if self.reply.len() != 9 + 16 * obs_dim {
            return Err(self.protocol_error("a hello of the wrong length"));
        }
        let bound = |i: usize| -> f32 {
            let at = 9 + 8 * i;
            let mut bytes = [0; 8];
            bytes.copy_from_slice(&self.reply[at..at + 8]);
            f64::from_le_bytes(bytes) as f32
        };
        let low: Vec<f32> = (0..obs_dim).map(bound).collect();
        let high: Vec<f32> = (obs_dim..2 * obs_dim).map(bound).collect();
        if low
            .iter()
            .zip(&high)
            .any(|(l, h)| l.partial_cmp(h).is_none_or(Ordering::is_gt))
        {
            return Err(EnvError::Bridge(format!(
                "{}: the observation bounds are not ordered: {low:?} to {high:?}",
                self.name
            )));
        }
        self.observation_space = BoxSpace::new(low, high);
        self.action_space = BoxSpace::uniform(act_dim, -1.0, 1.0);
        self.obs = vec![0.0; obs_dim];
        Ok(())
    }

    /// Starts a request frame: room for its length, then the message's byte.
    fn begin(&mut self, op: u8) {
        self.request.clear();
        self.request.extend_from_slice(&[0; 4]);
        self.request.push(op);
    }

    /// Sends the request begun by [`Self::begin`] in one write and reads the reply, which must
    /// be `op` and `len` bytes long.
    fn exchange(&mut self, op: u8, len: usize) -> Result<(), EnvError> {
        if let Some(why) = &self.broken {
            return Err(EnvError::Bridge(why.clone()));
        }
        let payload = (self.request.len() - 4) as u32;
        self.request[..4].copy_from_slice(&payload.to_le_bytes());
        if let Err(e) = self.stdin.write_all(&self.request) {
            return Err(self.died(&e));
        }
        self.receive()?;
        self.expect(op, Some(len))
    }

    fn receive(&mut self) -> Result<(), EnvError> {
        let mut header = [0; 4];
        if let Err(e) = self.stdout.read_exact(&mut header) {
            return Err(self.died(&e));
        }
        let len = u32::from_le_bytes(header) as usize;
        if len == 0 || len > MAX_FRAME {
            return Err(self.protocol_error(&format!("a frame of {len} bytes")));
        }
        self.reply.resize(len, 0);
        if let Err(e) = self.stdout.read_exact(&mut self.reply) {
            return Err(self.died(&e));
        }
        Ok(())
    }

    /// Checks the reply's kind and length; an `E` reply is the helper's own error, after which
    /// the episode must be restarted.
    fn expect(&mut self, op: u8, len: Option<usize>) -> Result<(), EnvError> {
        if self.reply[0] == b'E' {
            self.running = false;
            return Err(EnvError::Bridge(format!(
                "{}: {}",
                self.name,
                String::from_utf8_lossy(&self.reply[1..]).trim_end()
            )));
        }
        if self.reply[0] != op || len.is_some_and(|len| len != self.reply.len()) {
            return Err(self.protocol_error(&format!(
                "`{}` with {} bytes where `{}` was due",
                self.reply[0].escape_ascii(),
                self.reply.len(),
                op.escape_ascii()
            )));
        }
        Ok(())
    }

    /// Copies the `f32` observation at `at` in the reply, clipped into the declared bounds.
    fn read_obs(&mut self, at: usize) {
        for (v, bytes) in self.obs.iter_mut().zip(self.reply[at..].chunks_exact(4)) {
            *v = f32::from_le_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]);
        }
        self.observation_space.clip(&mut self.obs);
    }

    fn protocol_error(&mut self, what: &str) -> EnvError {
        self.fail(format!(
            "{}: the helper sent {what}, which breaks the protocol",
            self.name
        ))
    }

    /// The pipe failed: the helper exited or was killed. Reports how, with its last words.
    fn died(&mut self, e: &std::io::Error) -> EnvError {
        // The exit status is usually there within milliseconds of the pipe closing; a helper
        // that closed its pipe but lives on is killed, so this never waits long.
        let deadline = Instant::now() + Duration::from_secs(2);
        let status = loop {
            match self.child.try_wait() {
                Ok(Some(status)) => break status.to_string(),
                Ok(None) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(10))
                }
                Ok(None) => {
                    // Best effort: the helper is unusable either way, and the error says so.
                    let _ = self.child.kill();
                    break self
                        .child
                        .wait()
                        .map_or_else(|e| e.to_string(), |s| s.to_string());
                }
                Err(e) => break e.to_string(),
            }
        };
        // Its last words (a traceback, say) may still be in the pipe: let the reader catch up.
        while !self.stderr_reader.is_finished() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(10));
        }
        self.fail(format!(
            "{}: the Python helper is gone ({e}; {status})",
            self.name
        ))
    }

    fn fail(&mut self, message: String) -> EnvError {
        self.running = false;
        let tail: Vec<u8> = self
            .stderr
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .iter()
            .copied()
            .collect();
        let tail = String::from_utf8_lossy(&tail).trim().to_owned();
        let message = if tail.is_empty() {
            message
        } else {
            format!("{message}; its stderr ends with:\n{tail}")
        };
        self.broken = Some(message.clone());
        EnvError::Bridge(message)
    }
}

/// Reads `stream` to its end on a thread, keeping the last [`STDERR_TAIL`] bytes: an unread pipe
/// would block a chatty helper once its buffer fills.
fn drain_into(
    mut stream: impl Read + Send + 'static,
    tail: Arc<Mutex<VecDeque<u8>>>,
) -> JoinHandle<()> {
    std::thread::spawn(move || {
        let mut buf = [0; 1024];
        while let Ok(n @ 1..) = stream.read(&mut buf) {
            let mut tail = tail.lock().unwrap_or_else(PoisonError::into_inner);
            tail.extend(&buf[..n]);
            let excess = tail.len().saturating_sub(STDERR_TAIL);
            tail.drain(..excess);
        }
    })
}

impl Env for BridgeEnv {
    fn observation_space(&self) -> &BoxSpace {
        &self.observation_space
    }

    fn action_space(&self) -> &BoxSpace {
        &self.action_space
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<&[f32], EnvError> {
        // The first reset is seeded even without a seed, as native environments are, so that a
        // run is reproducible; later ones continue Gymnasium's own generator.
        let seed = seed.or((!self.seeded).then_some(DEFAULT_SEED));
        self.begin(b'R');
        self.request.push(u8::from(seed.is_some()));
        self.request
            .extend_from_slice(&seed.unwrap_or(0).to_le_bytes());
        self.exchange(b'O', 1 + 4 * self.obs.len())?;
        self.seeded = true;
        self.read_obs(1);
        self.running = true;
        Ok(&self.obs)
    }

    fn step(&mut self, action: &[f32]) -> Result<Step<'_>, EnvError> {
        if !self.running {
            return Err(EnvError::NeedsReset);
        }
        check_action(action, self.action_space.dim(), &mut self.clipped)?;
        self.begin(b'S');
        for a in &self.clipped {
            self.request.extend_from_slice(&a.to_le_bytes());
        }
        self.exchange(b'T', 19 + 4 * self.obs.len())?;
        let f64_at = |at: usize, reply: &[u8]| {
            let mut bytes = [0; 8];
            bytes.copy_from_slice(&reply[at..at + 8]);
            f64::from_le_bytes(bytes)
        };
        let reward = f64_at(1, &self.reply);
        let cost = f64_at(9, &self.reply);
        let (terminated, truncated) = (self.reply[17] != 0, self.reply[18] != 0);
        self.read_obs(19);
        self.running = !(terminated || truncated);
        Ok(Step {
            obs: &self.obs,
            reward,
            cost,
            terminated,
            truncated,
        })
    }

    fn render_svg(&self) -> Result<String, EnvError> {
        Err(EnvError::Unsupported(format!(
            "{} runs in Gymnasium, which polab cannot draw as SVG",
            self.name
        )))
    }

    fn heuristic(&self) -> Option<Box<dyn Controller>> {
        None
    }
}

impl Drop for BridgeEnv {
    fn drop(&mut self) {
        // Killing (rather than waiting for the helper to notice its closed stdin) makes drop
        // prompt; waiting reaps it, so no zombie is left. Errors mean it is already gone.
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The spec a `gym:` id resolves to: the Gymnasium id after the prefix, one frame, Gymnasium's
/// time limit. `None` if `id` has no `gym:` prefix.
pub(crate) fn resolve(id: &str) -> Option<Result<EnvSpec, EnvError>> {
    let gym_id = id.strip_prefix(PREFIX)?;
    Some(
        if gym_id.is_empty() || gym_id.chars().any(char::is_whitespace) {
            Err(EnvError::InvalidId {
                id: id.to_owned(),
                reason: format!(
                    "`{PREFIX}` must be followed by a Gymnasium id, such as gym:Pendulum-v1"
                ),
            })
        } else {
            Ok(EnvSpec::new(id, KIND, 1).param("id", gym_id))
        },
    )
}

fn build(spec: &EnvSpec, params: GymParams) -> Result<Box<dyn Env>, EnvError> {
    Ok(Box::new(BridgeEnv::spawn(&params, spec.max_episode_steps)?))
}

/// The `gym` kind.
pub(crate) fn kind() -> Kind {
    Kind::external(
        KIND,
        "any Gymnasium environment with Box spaces, in a Python subprocess",
        GymParams::check,
        build,
    )
}

/// The HalfCheetah-v5 observation with `exclude_current_positions_from_observation` (Gymnasium's
/// documentation): 8 positions (rootz, rooty, then the thigh, shin and foot angles of the back and
/// front legs), then 9 velocities (rootx, rootz, rooty and those six joints).
const HALF_CHEETAH_POSITIONS: usize = 8;

/// `HalfCheetahCost-v0` and `POHalfCheetah-v0` (thesis table 6.2, without rootx, which
/// Gymnasium leaves out by default: it grows without bound and the reward does not depend on it).
///
/// POHalfCheetah sees a window of L = 4 frames: the velocities are recoverable from two
/// consecutive positions, and four, as for POPendulum, leave room for accelerations.
pub(crate) fn specs() -> Vec<EnvSpec> {
    let mut kwargs = Params::new();
    kwargs.insert(
        "exclude_current_positions_from_observation".into(),
        true.into(),
    );
    let cheetah = |id: &str, seq_length: usize| {
        EnvSpec::new(id, KIND, seq_length)
            .max_episode_steps(1000)
            .param("id", "HalfCheetah-v5")
            .param("kwargs", kwargs.clone())
            .param("x_velocity_limit", HALF_CHEETAH_VELOCITY_LIMIT)
    };
    vec![
        cheetah("HalfCheetahCost-v0", 1),
        cheetah("POHalfCheetah-v0", 4)
            .param("keep", (0..HALF_CHEETAH_POSITIONS).collect::<Vec<_>>()),
    ]
}
