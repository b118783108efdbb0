//! Wide attention fused: per row and head, the scores, their softmax and the weighted values
//! in one pass, the weights kept for the backward pass; pieces of rows on every core.

use pulp::{Simd, WithSimd};

use burn::backend::Flex;
use burn::backend::flex::FlexTensor;
use burn::backend::ops::FloatTensorOps;

use super::simd::{dot, exp, fold_lanes, vectorized};
use super::{PIECE_ROWS, dims3, in_pieces, tensor, values};

/// The attention of [`FusedOps::wide_attention`] over every row, and the tapes of its pieces
/// when `keep`.
pub(super) fn attention_forward(
    qkv: &FlexTensor,
    heads: usize,
    keep: bool,
) -> (FlexTensor, Vec<AttentionTape>) {
    let [batch, len, width] = dims3(qkv);
    let dim = width / (3 * heads);
    let pieces = in_pieces(batch, batch * heads * len * len * dim, |start, rows| {
        let qkv = qkv.narrow(0, start, rows);
        let mut out = vec![0.0; rows * len * heads * dim];
        let mut probs = vec![0.0; rows * heads * len * len];
        vectorized(AttentionRows {
            qkv: &values(&qkv),
            len,
            heads,
            dim,
            out: &mut out,
            probs: &mut probs,
        });
        let tape = keep.then(|| AttentionTape {
            qkv,
            probs: tensor(probs, [rows * heads * len, len]),
            heads,
        });
        (tensor(out, [rows, len, heads * dim]), tape)
    });
    let (outs, tapes): (Vec<_>, Vec<_>) = pieces.into_iter().unzip();
    (
        Flex::float_cat(outs, 0),
        tapes.into_iter().flatten().collect(),
    )
}

/// The gradient of `qkv` from the tapes of [`attention_forward`] and that of its output.
pub(super) fn attention_backward(tapes: &[AttentionTape], grad: &FlexTensor) -> FlexTensor {
    let [batch, len, width] = dims3(grad);
    let pieces = in_pieces(batch, batch * len * len * width, |start, rows| {
        let tape = &tapes[start / PIECE_ROWS];
        let [_, len, width] = dims3(&tape.qkv);
        let mut dqkv = vec![0.0; rows * len * width];
        vectorized(AttentionRowsBackward {
            qkv: &values(&tape.qkv),
            probs: &values(&tape.probs),
            dout: &values(&grad.narrow(0, start, rows)),
            len,
            heads: tape.heads,
            dim: width / (3 * tape.heads),
            dqkv: &mut dqkv,
        });
        tensor(dqkv, [rows, len, width])
    });
    Flex::float_cat(pieces, 0)
}

/// What the backward pass of fused attention needs, for one piece of rows.
#[derive(Debug, Clone)]
pub(super) struct AttentionTape {
    /// `[rows, L, 3 C H]`.
    qkv: FlexTensor,
    /// The attention weights, `[rows C L, L]`.
    probs: FlexTensor,
    heads: usize,
}

/// One head's keys or values, or the gradient of its output, laid out `[H, L]` so that loops
/// over the window's positions run along contiguous memory.
#[inline(always)]
fn gather(qkv: &[f32], width: usize, offset: usize, len: usize, dim: usize, into: &mut [f32]) {
    for s in 0..len {
        for i in 0..dim {
            into[i * len + s] = qkv[s * width + offset + i];
        }
    }
}

/// The forward of [`FusedOps::wide_attention`] for a piece of rows.
struct AttentionRows<'a> {
    qkv: &'a [f32],
    len: usize,
    heads: usize,
    dim: usize,
    out: &'a mut [f32],
    /// `[rows, C, L, L]`.
    probs: &'a mut [f32],
}

impl WithSimd for AttentionRows<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let (len, heads, dim) = (self.len, self.heads, self.dim);
        let (width, scale) = (3 * heads * dim, 1.0 / (dim as f32).sqrt());
        let (mut keys, mut vals) = (vec![0.0; dim * len], vec![0.0; dim * len]);
        for (block, probs) in self.probs.chunks_exact_mut(len * len).enumerate() {
            let (b, c) = (block / heads, block % heads);
            let qkv = &self.qkv[b * len * width..][..len * width];
            gather(qkv, width, (heads + c) * dim, len, dim, &mut keys);
            gather(qkv, width, (2 * heads + c) * dim, len, dim, &mut vals);
            for (t, row) in probs.chunks_exact_mut(len).enumerate() {
                let q = &qkv[t * width + c * dim..][..dim];
                row.fill(0.0);
                for (qi, key) in q.iter().zip(keys.chunks_exact(len)) {
                    for (r, k) in row.iter_mut().zip(key) {
                        *r += qi * scale * k;
                    }
                }
                softmax(row);
                let out = &mut self.out[(b * len + t) * heads * dim + c * dim..][..dim];
                for (o, val) in out.iter_mut().zip(vals.chunks_exact(len)) {
                    *o = dot(row, val);
                }
            }
        }
    }
}

/// The backward of [`AttentionRows`]: with `P` a row of weights and `dP = dO V^T` its
/// gradient, the scores' gradient is `P (dP - P . dP)`, and those of q, k and v follow by the
/// rule of each product.
struct AttentionRowsBackward<'a> {
    qkv: &'a [f32],
    probs: &'a [f32],
    dout: &'a [f32],
    len: usize,
    heads: usize,
    dim: usize,
    dqkv: &'a mut [f32],
}

impl WithSimd for AttentionRowsBackward<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let (len, heads, dim) = (self.len, self.heads, self.dim);
        let (width, scale) = (3 * heads * dim, 1.0 / (dim as f32).sqrt());
        let mut buffers = vec![0.0; 4 * dim * len];
        let (mut dp, mut ds) = (vec![0.0; len], vec![0.0; len]);
        for (block, probs) in self.probs.chunks_exact(len * len).enumerate() {
            let (b, c) = (block / heads, block % heads);
            let qkv = &self.qkv[b * len * width..][..len * width];
            let dout = &self.dout[b * len * heads * dim..][..len * heads * dim];
            let dqkv = &mut self.dqkv[b * len * width..][..len * width];
            buffers.fill(0.0);
            let (keys, rest) = buffers.split_at_mut(dim * len);
            let (vals, rest) = rest.split_at_mut(dim * len);
            let (dkeys, dvals) = rest.split_at_mut(dim * len);
            gather(qkv, width, (heads + c) * dim, len, dim, keys);
            gather(qkv, width, (2 * heads + c) * dim, len, dim, vals);
            for (t, row) in probs.chunks_exact(len).enumerate() {
                let d_out = &dout[t * heads * dim + c * dim..][..dim];
                let q = &qkv[t * width + c * dim..][..dim];
                dp.fill(0.0);
                let per_unit = d_out.iter().zip(vals.chunks_exact(len));
                for ((g, val), dval) in per_unit.zip(dvals.chunks_exact_mut(len)) {
                    for ((d, v), (dv, p)) in dp.iter_mut().zip(val).zip(dval.iter_mut().zip(row)) {
                        *d += g * v;
                        *dv += g * p;
                    }
                }
                let mean = dot(row, &dp);
                for ((s, p), d) in ds.iter_mut().zip(row).zip(&dp) {
                    *s = p * (d - mean) * scale;
                }
                let dq = &mut dqkv[t * width + c * dim..][..dim];
                let per_unit = dq.iter_mut().zip(keys.chunks_exact(len));
                for ((dqi, key), (qi, dkey)) in
                    per_unit.zip(q.iter().zip(dkeys.chunks_exact_mut(len)))
                {
                    *dqi = dot(&ds, key);
                    for (dk, s) in dkey.iter_mut().zip(&ds) {
                        *dk += s * qi;
                    }
                }
            }
            for s in 0..len {
                for i in 0..dim {
                    dqkv[s * width + (heads + c) * dim + i] = dkeys[i * len + s];
                    dqkv[s * width + (2 * heads + c) * dim + i] = dvals[i * len + s];
                }
            }
        }
    }
}

/// A softmax in place, through [`exp`].
#[inline(always)]
fn softmax(row: &mut [f32]) {
    // A plain comparison rather than `f32::max`, whose NaN handling kept the lanes scalar.
    let max = fold_lanes(
        row,
        row,
        f32::NEG_INFINITY,
        |m, x, _| if x > m { x } else { m },
        f32::max,
    );
    for x in row.iter_mut() {
        *x = exp(*x - max);
    }
    let total = fold_lanes(row, row, 0.0, |t, x, _| t + x, |a, b| a + b);
    for x in row.iter_mut() {
        *x /= total;
    }
}
