//! Which device trains: one code path, the device picks the backend.

use std::sync::{Mutex, MutexGuard, PoisonError};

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

/// Seeds Burn's generator and holds it until the guard drops. Burn draws every random tensor,
/// initial weights among them, from one process-wide generator, so draws on parallel threads
/// (tests, a worker running several jobs) would interleave: what is drawn under the guard is
/// the same on every run.
pub(crate) fn seeded(device: &Device, seed: u64) -> MutexGuard<'static, ()> {
    static DRAWS: Mutex<()> = Mutex::new(());
    let guard = DRAWS.lock().unwrap_or_else(PoisonError::into_inner);
    device.seed(seed);
    guard
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::prelude::Tensor;
    use burn::tensor::Distribution;

    #[test]
    fn draws_under_the_guard_are_the_same_whatever_draws_beside_them() {
        let device = Device::flex();
        let draw = |seed| {
            let _draws = seeded(&device, seed);
            (0..5000)
                .map(|_| {
                    let t = Tensor::<1>::random([16], Distribution::Default, &device);
                    t.into_data().try_into_vec::<f32>().expect("f32")
                })
                .collect::<Vec<_>>()
        };
        let alone = [draw(1), draw(2)];
        assert_ne!(alone[0], alone[1], "the seeds draw differently");
        let beside = std::thread::scope(|s| {
            let (one, two) = (s.spawn(|| draw(1)), s.spawn(|| draw(2)));
            [one.join().expect("draws"), two.join().expect("draws")]
        });
        assert_eq!(alone, beside);
    }
}
