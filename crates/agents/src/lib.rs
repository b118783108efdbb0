//! polab-agents: safety-aware soft actor-critic with sequence encoders (thesis chapter 5), on
//! Burn. CPU through Burn's flex backend by default; the GPU through wgpu with the `wgpu`
//! feature, the same code on another device.

mod backend;
mod checkpoint;
pub mod duals;
pub mod encoder;
pub mod error;
pub mod events;
pub mod experience;
pub mod fused;
mod losses;
pub mod networks;
pub mod replay;
pub mod sac;
mod schedule;
mod target;
pub mod train;

use backend::seeded;
pub use backend::{Backend, threads};
pub use checkpoint::checkpoint_dir;
pub use encoder::{EncoderConfig, EncoderKind, PositionEmbedding};
pub use error::{CheckpointError, ConfigError, SacError, UpdateError};
pub use events::{Event, FileSink, LOGS, Sink, VecSink, rewind_logs};
pub use experience::{MixOrder, PretrainMix, PretrainPolicy, Replay};
pub use replay::{Batch, ReplayBuffer};
pub use sac::{Dims, ParamCounts, Sac, SacConfig, UpdateStats};
pub use train::{ResolveError, RunEnd, TrainConfig, TrainError, Trainer, resolve_config};
