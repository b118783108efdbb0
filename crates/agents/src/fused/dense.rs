//! A dense layer fused: `x w + b`, rectified or not, as one operation. Burn's `Linear` and
//! `relu` are three tracked operations (matmul, broadcast add, relu), each a pass into a fresh
//! buffer forwards and again backwards. Here the bias and the rectifier are one pass over the
//! matmul's output, in place, and backwards the rectifier's mask and the bias's column sums
//! are one vectorised pass each.

use burn::backend::Flex;
use burn::backend::flex::FlexTensor;
use burn::backend::ops::FloatTensorOps;

use pulp::{Simd, WithSimd};

use super::simd::vectorized;
use super::values;

/// What the backward pass reads: the input, the weights, and the output where it was rectified
/// (the rectifier's gradient passes where the output is positive).
#[derive(Debug, Clone)]
pub(super) struct DenseTape {
    x: FlexTensor,
    w: FlexTensor,
    rectified: Option<FlexTensor>,
}

impl DenseTape {
    /// The tape of the layer that took `x` and `w` to `out`.
    pub(super) fn new(x: FlexTensor, w: FlexTensor, out: &FlexTensor, relu: bool) -> Self {
        Self {
            x,
            w,
            rectified: relu.then(|| out.clone()),
        }
    }
}

/// `x w + b`, rectified when `relu` (NaN passing through, as Burn's `relu`).
///
/// # Shapes
/// `x` `[B, K]`, `w` `[K, N]`, `b` `[N]` -> `[B, N]`
pub(super) fn dense_forward(
    x: &FlexTensor,
    w: &FlexTensor,
    b: &FlexTensor,
    relu: bool,
) -> FlexTensor {
    let out = Flex::float_matmul(x.clone(), w.clone());
    // The matmul's output is this function's alone, so it is changed in place.
    let mut data = out.into_data();
    let values_out = data.as_mut_slice::<f32>().expect("f32 output");
    vectorized(Biased {
        out: values_out,
        b: &values(b),
        relu,
    });
    FlexTensor::from_data(data)
}

/// `out += b` row by row, then `max(0, .)` when `relu`.
struct Biased<'a> {
    out: &'a mut [f32],
    b: &'a [f32],
    relu: bool,
}

impl WithSimd for Biased<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        for row in self.out.chunks_exact_mut(self.b.len()) {
            for (o, b) in row.iter_mut().zip(self.b) {
                *o += b;
            }
            if self.relu {
                // A select, not a branch: the signs of a layer's outputs follow no pattern.
                for o in row.iter_mut() {
                    *o = if *o <= 0.0 { 0.0 } else { *o };
                }
            }
        }
    }
}

/// The rectifier's gradient: `grad` where `out` is positive (or NaN, as in Burn's), else 0.
struct Rectified<'a> {
    out: &'a [f32],
    grad: &'a [f32],
    dz: &'a mut [f32],
}

impl WithSimd for Rectified<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        for (d, (g, o)) in self.dz.iter_mut().zip(self.grad.iter().zip(self.out)) {
            // `|`, not `||`: a select the loop vectorises, not a branch per element.
            *d = if (*o > 0.0) | o.is_nan() { *g } else { 0.0 };
        }
    }
}

/// `sums +=` the column sums of `rows`, rows as wide as `sums`.
struct ColumnSums<'a> {
    rows: &'a [f32],
    sums: &'a mut [f32],
}

impl WithSimd for ColumnSums<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        for row in self.rows.chunks_exact(self.sums.len()) {
            self.sums.iter_mut().zip(row).for_each(|(s, d)| *s += d);
        }
    }
}

/// The gradients of `x`, `w` and `b`, each where `wants` asks for it, from the tape of
/// [`dense_forward`] and the gradient of its output.
pub(super) fn dense_backward(
    tape: &DenseTape,
    grad: &FlexTensor,
    wants: [bool; 3],
) -> [Option<FlexTensor>; 3] {
    let width = tape.w.layout().shape()[1];
    let dz = match &tape.rectified {
        Some(out) => {
            let grad = values(grad);
            let mut dz = vec![0.0f32; grad.len()];
            vectorized(Rectified {
                out: &values(out),
                grad: &grad,
                dz: &mut dz,
            });
            super::tensor(dz, [grad.len() / width, width])
        }
        None => grad.clone(),
    };
    let db = wants[2].then(|| {
        let mut sums = vec![0.0f32; width];
        vectorized(ColumnSums {
            rows: &values(&dz),
            sums: &mut sums,
        });
        super::tensor(sums, [width])
    });
    let dx =
        wants[0].then(|| Flex::float_matmul(dz.clone(), Flex::float_transpose(tape.w.clone())));
    let dw = wants[1].then(|| Flex::float_matmul(Flex::float_transpose(tape.x.clone()), dz));
    [dx, dw, db]
}
