//! Elementwise arithmetic that vectorises: an `exp` without libm calls, and loops shaped so
//! that the compiler keeps lanes in vector registers. Callers run these inside a
//! [`pulp::WithSimd`] kernel, run through [`vectorized`] for the instruction set they suit.

/// Runs `kernel` compiled for AVX2 and FMA where the CPU has them, else for the widest
/// instruction set it has. For kernels whose loops are shaped for eight lanes (the dense
/// layers'), and for those of [`vectorized_along`] whose lengths would leave AVX-512 a
/// remainder (attention's windows of 40 ran slower).
pub(super) fn vectorized<K: pulp::WithSimd>(kernel: K) -> K::Output {
    #[cfg(target_arch = "x86_64")]
    if let Some(simd) = pulp::x86::V3::try_new() {
        return pulp::Simd::vectorize(simd, kernel);
    }
    pulp::Arch::new().dispatch(kernel)
}

/// [`vectorized`], but under AVX-512 where the kernel's loops run `lanes` long and that is a
/// multiple of sixteen, so that no remainder is left to scalar code. The kernels' arithmetic
/// is written lane by lane, so both instruction sets give the same bits.
pub(super) fn vectorized_along<K: pulp::WithSimd>(lanes: usize, kernel: K) -> K::Output {
    #[cfg(target_arch = "x86_64")]
    if lanes.is_multiple_of(16)
        && let Some(simd) = pulp::x86::V4::try_new()
    {
        return pulp::Simd::vectorize(simd, kernel);
    }
    vectorized(kernel)
}

/// [`vectorized_along`], or with `scalar` the kernel in scalar code, lane by lane: what the
/// tests hold every instruction set to.
#[cfg(test)]
pub(super) fn vectorized_or_scalar<K: pulp::WithSimd>(
    scalar: bool,
    lanes: usize,
    kernel: K,
) -> K::Output {
    if scalar {
        pulp::Simd::vectorize(pulp::Scalar::new(), kernel)
    } else {
        vectorized_along(lanes, kernel)
    }
}

/// `e^x` for f32 without a libm call, so that loops over it vectorise: `2^k e^r` with
/// `k = round(x / ln 2)` and Cephes' degree-6 polynomial for `e^r` (`|r| <= ln 2 / 2`), in
/// fused multiply-adds; within 3e-7 of `e^x` relatively (some 2.5 ulp), saturating at `e^-87`
/// and `e^88`.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Adding 1.5 * 2^23 rounds x / ln 2 to the integer k and leaves k (here within
    // -126..=127) in the low bits of the sum's mantissa: no `floor`, and no `k as i32`, which
    // saturates lane by lane and kept the loop scalar.
    const SHIFT: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let shifted = x.mul_add(std::f32::consts::LOG2_E, SHIFT);
    let k = shifted - SHIFT;
    let r = k.mul_add(-LN2_LO, k.mul_add(-LN2_HI, x));
    let p = 1.987_569_1e-4_f32.mul_add(r, 1.398_199_9e-3);
    let p = p.mul_add(r, 8.333_452e-3);
    let p = p.mul_add(r, 4.166_579_6e-2);
    let p = p.mul_add(r, 1.666_666_5e-1);
    let p = p.mul_add(r, 0.5);
    let er = (p * r).mul_add(r, r) + 1.0;
    let biased = shifted
        .to_bits()
        .wrapping_sub(SHIFT.to_bits())
        .wrapping_add(127);
    er * f32::from_bits(biased << 23)
}

/// `e^x` for `x <= 0`, a softmax's score less its maximum, in fewer instructions than
/// [`exp`]: `2^y` for `y = x log2 e`, whose split into `k = round(y)` and `f = y - k` is
/// exact (where `e^x`'s needs two steps), and a degree-5 polynomial for `2^f` (|f| <= 1/2,
/// fitted here for relative error, within 3e-7; with `y`'s rounding, `e^x` within 4e-7).
/// Weights are normalised, so what `y`'s rounding costs the smallest is far below what they
/// weigh. Below `2^-100` it is zero, a weight that has vanished (under [`VANISHED`]), so
/// that its products are not subnormal (those of a small weight and a small gradient may
/// still be: they cost time, not accuracy); NaN stays NaN.
#[inline(always)]
pub fn exp_nonpositive(x: f32) -> f32 {
    const SHIFT: f32 = 12_582_912.0;
    let y = x * std::f32::consts::LOG2_E;
    let shifted = y + SHIFT;
    let k = shifted - SHIFT;
    let f = y - k;
    let p = 1.327_641_8e-3_f32.mul_add(f, 9.675_541e-3);
    let p = p.mul_add(f, 5.550_713_5e-2);
    let p = p.mul_add(f, 0.240_221_2);
    let p = p.mul_add(f, 0.693_146_94);
    let p = p.mul_add(f, 1.0);
    let biased = shifted
        .to_bits()
        .wrapping_sub(SHIFT.to_bits())
        .wrapping_add(127);
    // Far below, `k`'s bits are garbage and so is the product; the selection drops it, one
    // comparison where a clamp of `y` and a flush of the result took two.
    if y < -100.0 {
        0.0
    } else {
        p * f32::from_bits(biased << 23)
    }
}

/// The logistic function through [`exp`].
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// `tanh` through [`exp`]: `1 - 2 / (e^2x + 1)`, exact to ~1e-7 absolute.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    1.0 - 2.0 / (exp(2.0 * x) + 1.0)
}

/// Below this a gradient has vanished: added to any gradient of normal size it changes
/// nothing (an f32 keeps 24 bits), and left in, the products of such values fall below
/// `f32::MIN_POSITIVE`, where the CPU computes each multiply-add in microcode, some hundred
/// times slower. Long windows meet them: backpropagation through a few hundred steps shrinks
/// a recurrent layer's gradient that far.
const VANISHED: f32 = 1e-30;

/// `x`, or zero where `|x|` is below [`VANISHED`]; branch-free, so loops over it vectorise.
#[inline(always)]
pub fn flush_vanished(x: f32) -> f32 {
    if x.abs() < VANISHED { 0.0 } else { x }
}

/// An elementwise function of `I` inputs and `O` outputs, for [`map_lanes`]. A trait rather
/// than a closure so that the call is always inlined: a large closure is left out of line,
/// compiled without the SIMD instruction set of the kernel that calls it.
pub(super) trait Lanes<const I: usize, const O: usize> {
    /// The outputs for one position.
    fn apply(x: [f32; I]) -> [f32; O];
}

/// `outputs[o][j] = F::apply(inputs[..][j])[o]` for every `j`, through local arrays as wide as
/// a vector of the instruction set `S`: sixteen lanes where it has sixteen (AVX-512), else
/// eight. The compiler can then keep each lane in a vector register, which it will not do
/// across a dozen slices it cannot prove apart.
#[inline(always)]
pub(super) fn map_lanes<S: pulp::Simd, F: Lanes<I, O>, const I: usize, const O: usize>(
    inputs: [&[f32]; I],
    outputs: [&mut [f32]; O],
) {
    if size_of::<S::f32s>() == 16 * size_of::<f32>() {
        map_lanes_by::<F, I, O, 16>(inputs, outputs);
    } else {
        map_lanes_by::<F, I, O, 8>(inputs, outputs);
    }
}

/// [`map_lanes`], `W` lanes at a time.
#[inline(always)]
fn map_lanes_by<F: Lanes<I, O>, const I: usize, const O: usize, const W: usize>(
    inputs: [&[f32]; I],
    mut outputs: [&mut [f32]; O],
) {
    let n = outputs[0].len();
    let mut j = 0;
    while j + W <= n {
        let lanes: [&[f32; W]; I] = inputs.map(|s| s[j..j + W].try_into().expect("W wide"));
        let mut out = [[0.0f32; W]; O];
        for l in 0..W {
            let v = F::apply(lanes.map(|s| s[l]));
            for o in 0..O {
                out[o][l] = v[o];
            }
        }
        for (dst, src) in outputs.iter_mut().zip(&out) {
            dst[j..j + W].copy_from_slice(src);
        }
        j += W;
    }
    for j in j..n {
        let v = F::apply(inputs.map(|s| s[j]));
        for (dst, v) in outputs.iter_mut().zip(v) {
            dst[j] = v;
        }
    }
}

/// `a . b` in 32 partial sums, four vectors of them: in a single vector of sums each step
/// waited on the last one's addition, and long dots ran at a quarter of the multipliers' rate.
/// The four are added lane by lane before the lanes are merged one by one.
#[inline(always)]
pub(super) fn dot(a: &[f32], b: &[f32]) -> f32 {
    let (a32, b32) = (a.chunks_exact(32), b.chunks_exact(32));
    let (a8, b8) = (
        a32.remainder().chunks_exact(8),
        b32.remainder().chunks_exact(8),
    );
    let mut tail = 0.0;
    for (x, y) in a8.remainder().iter().zip(b8.remainder()) {
        tail = x.mul_add(*y, tail);
    }
    let mut lanes = [0.0f32; 8];
    for (x, y) in a8.zip(b8) {
        for l in 0..8 {
            lanes[l] = x[l].mul_add(y[l], lanes[l]);
        }
    }
    let mut wide = [0.0f32; 32];
    for (x, y) in a32.zip(b32) {
        for l in 0..32 {
            wide[l] = x[l].mul_add(y[l], wide[l]);
        }
    }
    for l in 0..8 {
        lanes[l] += (wide[l] + wide[l + 8]) + (wide[l + 16] + wide[l + 24]);
    }
    lanes.into_iter().fold(tail, |a, b| a + b)
}

/// Part `k` of a row of gates `n` wide.
#[inline(always)]
pub(super) fn part(row: &[f32], k: usize, n: usize) -> &[f32] {
    &row[k * n..][..n]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn elementwise_functions_match_the_standard_library() {
        for i in -3480..=3520 {
            let x = i as f32 * 0.025; // -87 to 88, the range exp does not saturate in
            let e = f64::from(x).exp();
            assert!(
                (f64::from(exp(x)) - e).abs() <= 3e-7 * e,
                "exp({x}) = {} vs {e}",
                exp(x)
            );
            assert!(
                (sigmoid(x) - 1.0 / (1.0 + (-x).exp())).abs() < 2e-7,
                "sigmoid({x})"
            );
            assert!((tanh(x) - x.tanh()).abs() < 2e-7, "tanh({x})");
        }
        assert_eq!(exp(-1000.0), exp(-87.0), "saturates below");
        assert!(
            exp(-1000.0) > 0.0 && exp(1000.0).is_finite(),
            "saturates above"
        );
        assert!(sigmoid(-200.0) < 1e-37 && sigmoid(200.0) == 1.0);
        for i in -3480..=0 {
            let x = i as f32 * 0.025;
            let e = f64::from(x).exp();
            assert!(
                (f64::from(exp_nonpositive(x)) - e).abs() <= 4e-7 * e + 1e-9,
                "exp_nonpositive({x}) = {} vs {e}",
                exp_nonpositive(x)
            );
        }
        assert_eq!(exp_nonpositive(0.0), 1.0);
        for vanished in [-69.4, -1000.0, f32::MIN, f32::NEG_INFINITY] {
            assert_eq!(exp_nonpositive(vanished), 0.0, "e^{vanished} has vanished");
        }
        assert!(exp_nonpositive(-69.0).is_normal());
        assert!(exp_nonpositive(f32::NAN).is_nan());
        for tiny in [1e-31, -1e-36, f32::MIN_POSITIVE / 4.0] {
            assert_eq!(flush_vanished(tiny), 0.0, "{tiny} has vanished");
        }
        for kept in [1e-29, -3e-12, 0.5, f32::MAX] {
            assert_eq!(flush_vanished(kept), kept, "{kept} is kept");
        }
        assert_eq!((tanh(-50.0), tanh(50.0)), (-1.0, 1.0));
    }
}
