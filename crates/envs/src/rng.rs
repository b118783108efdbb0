//! The random number generator every native environment and the random controller draw from.

/// The random number generator every native environment draws from.
///
/// PCG64-MCG is fast, small and specified bit for bit, so a seed names the same trajectory on
/// every platform and every release of `rand_pcg`.
pub type EnvRng = rand_pcg::Pcg64Mcg;
