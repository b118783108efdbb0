//! polab-envs: partially observable, safety-constrained environments for reinforcement learning.
//!
//! The benchmark of the thesis (chapter 6): Canon, Sail, Growing Flowers and MoveNd, plus
//! Gymnasium's Pendulum and its partially observable variant, each with a safety cost, a
//! heuristic controller and an SVG renderer; and, through the [`bridge`] to a Python subprocess,
//! any Gymnasium environment (`gym:HalfCheetah-v5`) and the thesis's HalfCheetah wrappers
//! (`HalfCheetahCost-v0`, `POHalfCheetah-v0`). Every environment emits single frames; the agent
//! sees the last L of them through a [`Window`], L being the id's `seq_length`.
//!
//! ```
//! use polab_envs::{Registry, Window, rollout};
//!
//! let registry = Registry::standard();
//! let spec = registry.spec("POPendulum-v0")?;
//! let mut env = registry.make(&spec.id)?;
//! let mut heuristic = env.heuristic().expect("native environments have one");
//! let episode = rollout::run_episode(env.as_mut(), heuristic.as_mut(), spec.seq_length, Some(1))?;
//! assert_eq!(episode.length, 200);
//! # Ok::<(), polab_envs::EnvError>(())
//! ```
//!
//! The modules, from the bottom up: `error`, `rng`, `space`, `window` and `render`; then
//! `controller`, `env` and `spec`; `kind` (an entry point with its parameters); the
//! environments, [`native`] and [`bridge`], which define their kinds; the `registry` over them;
//! [`rollout`] beside it. None names one above it (`scripts/module-cycles crates/envs`).

pub mod bridge;
mod controller;
mod env;
mod error;
mod kind;
pub mod native;
mod registry;
mod render;
mod rng;
pub mod rollout;
mod space;
mod spec;
mod window;

pub use controller::{Controller, RandomController};
pub use env::{DEFAULT_SEED, Env, Model, NativeEnv, Outcome, Step, check_action};
pub use error::{EnvError, ParamError};
pub use kind::{BuildFn, ExternalBuildFn, Kind};
pub use registry::Registry;
pub use rng::EnvRng;
pub use space::BoxSpace;
pub use spec::{EnvSpec, Params};
pub use window::Window;
