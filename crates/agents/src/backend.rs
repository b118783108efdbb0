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
