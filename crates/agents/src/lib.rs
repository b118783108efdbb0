//! polab-agents: safety-aware soft actor-critic with sequence encoders (thesis chapter 5), on
//! Burn. CPU through Burn's flex backend by default; the GPU through wgpu with the `wgpu`
//! feature, the same code on another device.

mod backend;
mod checkpoint;
pub mod duals;
pub mod encoder;
pub mod events;
pub mod fused;
pub mod networks;
pub mod replay;
pub mod sac;
mod target;
pub mod train;

pub use backend::{Backend, threads};
pub use encoder::{EncoderConfig, EncoderKind, PositionEmbedding};
pub use events::{Event, FileSink, Sink, VecSink};
pub use replay::{Batch, ReplayBuffer};
pub use sac::{Dims, ParamCounts, Sac, SacConfig, UpdateError, UpdateStats};
pub use train::{PretrainPolicy, RunEnd, TrainConfig, TrainError, Trainer};
