//! The native module `polab_envs._native`: polab's environments, driven from Python.
//!
//! The Python package `polab_envs` wraps [`NativeEnv`] in a Gymnasium environment and registers
//! every native id of [`Registry::standard`] as `polab/<ID>`. Observations and actions cross the
//! boundary through Python's buffer protocol, into and out of float32 NumPy arrays that the
//! Python side owns, so that a step makes no Python object per component.

use std::sync::{Mutex, MutexGuard, OnceLock};

use polab_envs::{Controller, Env, EnvError, EnvSpec, Params, Registry, Window, bridge, rollout};
use pyo3::buffer::PyBuffer;
use pyo3::exceptions::{PyKeyError, PyNotImplementedError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;

/// The registry every environment is built from, made once per process.
fn registry() -> &'static Registry {
    static REGISTRY: OnceLock<Registry> = OnceLock::new();
    REGISTRY.get_or_init(Registry::standard)
}

/// polab's error as the Python exception a caller expects, with polab's message.
fn to_py(error: EnvError) -> PyErr {
    let message = error.to_string();
    match error {
        EnvError::UnknownId { .. } | EnvError::UnknownKind { .. } => PyKeyError::new_err(message),
        EnvError::InvalidId { .. }
        | EnvError::InvalidParams { .. }
        | EnvError::DuplicateId(_)
        | EnvError::ActionSize { .. }
        | EnvError::NonFiniteAction { .. } => PyValueError::new_err(message),
        EnvError::NeedsReset | EnvError::Bridge(_) => PyRuntimeError::new_err(message),
        EnvError::Unsupported(_) => PyNotImplementedError::new_err(message),
    }
}

/// What asking an environment without a heuristic controller for one raises.
fn no_heuristic(id: &str) -> PyErr {
    PyNotImplementedError::new_err(format!("`{id}` has no heuristic controller"))
}

/// Whether `spec` is simulated in this process. The bridged ids (kind `gym`) are Gymnasium
/// environments already: from Python they are made with Gymnasium, not through the bridge's
/// second interpreter.
fn is_native(spec: &EnvSpec) -> bool {
    spec.kind != bridge::KIND
}

/// The registered spec of the native id `id`, every parameter of its kind filled in (the id's
/// own values over the kind's defaults).
fn native_spec(id: &str) -> PyResult<EnvSpec> {
    let mut spec = registry().spec(id).map_err(to_py)?;
    if !is_native(&spec) {
        return Err(PyValueError::new_err(format!(
            "`{id}` is a Gymnasium environment that polab runs through its bridge: make it with \
             gymnasium.make (its `id` parameter names it), not from polab_envs"
        )));
    }
    if let Some(kind) = registry().kinds().find(|kind| kind.name() == spec.kind) {
        let mut params = kind.defaults().clone();
        params.extend(std::mem::take(&mut spec.params));
        spec.params = params;
    }
    Ok(spec)
}

/// The spec of the native id `id` with `params_json` (a JSON object) applied: the keys
/// `seq_length` and `max_episode_steps` set those, every other key a parameter of its kind.
fn overridden_spec(id: &str, params_json: &str) -> PyResult<EnvSpec> {
    let overrides: Params = serde_json::from_str(params_json).map_err(|e| {
        PyValueError::new_err(format!("parameters of `{id}` are not a JSON object: {e}"))
    })?;
    native_spec(id)?.with_overrides(&overrides).map_err(to_py)
}

/// Every native id of polab's registry, in registration order.
#[pyfunction]
fn ids() -> Vec<String> {
    registry()
        .specs()
        .filter(|spec| is_native(spec))
        .map(|spec| spec.id.clone())
        .collect()
}

/// The spec of the native id `id` as JSON: `id`, `kind`, `seq_length`, `max_episode_steps` and
/// `params`, every parameter of its kind with the value the id gives it.
#[pyfunction]
fn spec_json(id: &str) -> PyResult<String> {
    let spec = native_spec(id)?;
    serde_json::to_string(&spec).map_err(|e| PyValueError::new_err(e.to_string()))
}

/// Runs the heuristic controller of the native id `id` (with the overrides `params_json`) for
/// `episodes` episodes, as `polab envs rollout` does, without the GIL: the first episode is
/// reset with `seed`, the others continue its stream. Returns `(return, cost, length)` of each.
#[pyfunction]
#[pyo3(signature = (id, episodes, seed, params_json = "{}"))]
fn heuristic_episodes(
    py: Python<'_>,
    id: &str,
    episodes: usize,
    seed: u64,
    params_json: &str,
) -> PyResult<Vec<(f64, f64, usize)>> {
    let spec = overridden_spec(id, params_json)?;
    let mut env = registry().build(&spec).map_err(to_py)?;
    let mut heuristic = env.heuristic().ok_or_else(|| no_heuristic(id))?;
    let run = py.detach(|| {
        rollout::run_episodes(
            env.as_mut(),
            heuristic.as_mut(),
            spec.seq_length,
            episodes,
            seed,
        )
    });
    Ok(run
        .map_err(to_py)?
        .into_iter()
        .map(|episode| (episode.ret, episode.cost, episode.length))
        .collect())
}

/// Which frames an observation holds.
enum View {
    /// The newest frame alone.
    Frame,
    /// The last L frames: the heuristic's window is the observation.
    Heuristic,
    /// A window of another length.
    Own(Window),
}

/// One environment with the windows its observations and its heuristic read.
struct State {
    env: Box<dyn Env>,
    /// The last L frames, L the spec's `seq_length`: what the heuristic reads, as in polab's
    /// rollouts, whatever the observations hold.
    window: Window,
    view: View,
    /// Made with the environment, so it sees every step of every episode.
    heuristic: Option<Box<dyn Controller>>,
    /// The current action, copied from Python.
    action: Vec<f32>,
}

impl State {
    fn observation(&self) -> &[f32] {
        match &self.view {
            View::Frame => self.window.latest(),
            View::Heuristic => self.window.as_slice(),
            View::Own(window) => window.as_slice(),
        }
    }
}

/// A polab environment. `polab_envs.PolabEnv` is the Gymnasium environment around it.
#[pyclass(module = "polab_envs._native", name = "Env")]
struct NativeEnv {
    id: String,
    seq_length: usize,
    max_episode_steps: Option<usize>,
    frame_low: Vec<f32>,
    frame_high: Vec<f32>,
    action_dim: usize,
    window: usize,
    // PyO3 needs a class to be Sync (Python may call it from any thread); one Python
    // environment is stepped by one caller at a time, so the lock is never contended.
    state: Mutex<State>,
}

impl NativeEnv {
    fn state(&self) -> PyResult<MutexGuard<'_, State>> {
        self.state.lock().map_err(|_| {
            PyRuntimeError::new_err("the environment panicked in an earlier call; make a new one")
        })
    }
}

#[pymethods]
impl NativeEnv {
    /// Builds the native id `id` with the overrides `params_json` (see `overridden_spec`).
    /// Observations hold the last `window` frames, or L (`seq_length`) when `window` is None.
    #[new]
    #[pyo3(signature = (id, params_json = "{}", window = Some(1)))]
    fn new(id: &str, params_json: &str, window: Option<usize>) -> PyResult<Self> {
        let spec = overridden_spec(id, params_json)?;
        let env = registry().build(&spec).map_err(to_py)?;
        let window = window.unwrap_or(spec.seq_length);
        if window == 0 {
            return Err(PyValueError::new_err(
                "window must be at least 1 (1: single frames)",
            ));
        }
        let dim = env.observation_space().dim();
        let view = match window {
            1 => View::Frame,
            w if w == spec.seq_length => View::Heuristic,
            w => View::Own(Window::new(w, dim)),
        };
        Ok(Self {
            id: spec.id.clone(),
            seq_length: spec.seq_length,
            max_episode_steps: spec.max_episode_steps,
            frame_low: env.observation_space().low().to_vec(),
            frame_high: env.observation_space().high().to_vec(),
            action_dim: env.action_space().dim(),
            window,
            state: Mutex::new(State {
                window: Window::new(spec.seq_length, dim),
                view,
                heuristic: env.heuristic(),
                action: Vec::with_capacity(env.action_space().dim()),
                env,
            }),
        })
    }

    /// The registered id.
    #[getter]
    fn id(&self) -> &str {
        &self.id
    }

    /// L, the id's window length (its `seq_length`, after overrides).
    #[getter]
    fn seq_length(&self) -> usize {
        self.seq_length
    }

    /// polab's own time limit, or None.
    #[getter]
    fn max_episode_steps(&self) -> Option<usize> {
        self.max_episode_steps
    }

    /// Lower bounds of one frame.
    #[getter]
    fn frame_low(&self) -> Vec<f32> {
        self.frame_low.clone()
    }

    /// Upper bounds of one frame.
    #[getter]
    fn frame_high(&self) -> Vec<f32> {
        self.frame_high.clone()
    }

    /// Number of action components (each in [-1, 1]).
    #[getter]
    fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Frames per observation (1: single frames).
    #[getter]
    fn window(&self) -> usize {
        self.window
    }

    /// Starts an episode (reseeding when `seed` is given) and writes the first observation into
    /// `out`, a float32 buffer of `window * frame_dim` elements.
    #[pyo3(signature = (seed, out))]
    fn reset(&self, py: Python<'_>, seed: Option<u64>, out: PyBuffer<f32>) -> PyResult<()> {
        let mut guard = self.state()?;
        let state = &mut *guard;
        let first = state.env.reset(seed).map_err(to_py)?;
        state.window.reset(first);
        if let View::Own(window) = &mut state.view {
            window.reset(first);
        }
        if let Some(heuristic) = &mut state.heuristic {
            heuristic.reset();
        }
        out.copy_from_slice(py, state.observation())
    }

    /// Applies `action` (a float32 buffer) and writes the next observation into `out`; returns
    /// `(reward, cost, terminated, truncated)`.
    fn step(
        &self,
        py: Python<'_>,
        action: PyBuffer<f32>,
        out: PyBuffer<f32>,
    ) -> PyResult<(f64, f64, bool, bool)> {
        let mut guard = self.state()?;
        let state = &mut *guard;
        state.action.resize(action.item_count(), 0.0);
        action.copy_to_slice(py, &mut state.action)?;
        let step = state.env.step(&state.action).map_err(to_py)?;
        let result = (step.reward, step.cost, step.terminated, step.truncated);
        state.window.push(step.obs);
        if let View::Own(window) = &mut state.view {
            window.push(step.obs);
        }
        out.copy_from_slice(py, state.observation())?;
        Ok(result)
    }

    /// Writes the heuristic controller's action for the current observation into `out`. The
    /// controller may keep state between steps (Canon's counts down the flights it predicted),
    /// so it acts as polab's rollouts use it: once per step.
    fn heuristic_action(&self, py: Python<'_>, out: PyBuffer<f32>) -> PyResult<()> {
        let mut guard = self.state()?;
        let state = &mut *guard;
        let Some(heuristic) = &mut state.heuristic else {
            return Err(no_heuristic(&self.id));
        };
        state.action.resize(self.action_dim, 0.0);
        heuristic.act(&state.window, &mut state.action);
        out.copy_from_slice(py, &state.action)
    }

    /// The current state drawn as a standalone SVG document.
    fn render_svg(&self) -> PyResult<String> {
        self.state()?.env.render_svg().map_err(to_py)
    }
}

/// polab's environments: [`NativeEnv`], the native ids, their specs and their heuristics.
#[pymodule]
#[pyo3(name = "_native")]
fn polab_envs_native(module: &Bound<'_, PyModule>) -> PyResult<()> {
    module.add_class::<NativeEnv>()?;
    module.add_function(wrap_pyfunction!(ids, module)?)?;
    module.add_function(wrap_pyfunction!(spec_json, module)?)?;
    module.add_function(wrap_pyfunction!(heuristic_episodes, module)?)?;
    Ok(())
}
