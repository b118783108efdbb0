//! Which device trains: one code path, the device picks the backend.

use burn::prelude::Device;
use serde::{Deserialize, Serialize};

/// A compute backend.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// Burn's pure-Rust CPU backend, flex (faster here than the deprecated ndarray).
    #[default]
    Cpu,
    /// The default GPU through wgpu; needs the `wgpu` cargo feature.
    Gpu,
}

impl Backend {
    /// The base (non-autodiff) device of this backend, or an error naming the missing feature.
    pub fn device(self) -> Result<Device, String> {
        match self {
            Self::Cpu => Ok(Device::flex()),
            #[cfg(feature = "wgpu")]
            Self::Gpu => Ok(Device::wgpu(burn::prelude::DeviceKind::DefaultDevice)),
            #[cfg(not(feature = "wgpu"))]
            Self::Gpu => Err(
                "this polab was built without the GPU backend: rebuild with `--features wgpu`"
                    .into(),
            ),
        }
    }
}

/// Threads one learner may use, for the update's tasks and the fused layers' pieces:
/// `POLAB_THREADS` when set (a worker running one job per core wants 1), else one per core.
/// Results do not depend on it.
pub fn threads() -> usize {
    std::env::var("POLAB_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .filter(|&n: &usize| n > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}
