//! Wide attention fused: per row and head, the scores, their softmax and the weighted values
//! in one pass, the weights kept for the backward pass; pieces of rows on every core. Every
//! loop runs along the window's queries, in vector lanes.

use pulp::{Simd, WithSimd};

use burn::backend::Flex;
use burn::backend::flex::FlexTensor;
use burn::backend::ops::FloatTensorOps;

use super::simd::{dot, exp, vectorized};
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
        // Without a tape, one block's weights at a time, in a buffer the kernel reuses.
        let mut probs = vec![0.0; if keep { rows * heads } else { 1 } * len * len];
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
    /// The attention weights, `[rows C L, L]`, each block of `L x L` transposed: key by query.
    probs: FlexTensor,
    heads: usize,
}

/// `dim` units at `offset` of every position of `rows` (`len` rows `width` wide), laid out
/// `[H, L]` so that loops over the window's positions run along contiguous memory.
#[inline(always)]
fn gather(rows: &[f32], width: usize, offset: usize, len: usize, dim: usize, into: &mut [f32]) {
    for s in 0..len {
        for i in 0..dim {
            into[i * len + s] = rows[s * width + offset + i];
        }
    }
}

/// The inverse of [`gather`]: `[H, L]` back into `dim` units at `offset` of every position.
#[inline(always)]
fn scatter(from: &[f32], width: usize, offset: usize, len: usize, dim: usize, rows: &mut [f32]) {
    for s in 0..len {
        for i in 0..dim {
            rows[s * width + offset + i] = from[i * len + s];
        }
    }
}

/// `acc += a x`, elementwise, in fused multiply-adds.
#[inline(always)]
fn add_scaled(acc: &mut [f32], a: f32, x: &[f32]) {
    for (acc, x) in acc.iter_mut().zip(x) {
        *acc = a.mul_add(*x, *acc);
    }
}

/// The forward of [`FusedOps::wide_attention`] for a piece of rows. Every block of weights is
/// kept transposed, a column of queries per key, so that each pass runs along the queries: the
/// softmax's maxima and sums are then elementwise across columns, with no sum across lanes.
/// (Row by row, at heads 3 wide, merging lanes took more time than multiplying.)
struct AttentionRows<'a> {
    qkv: &'a [f32],
    len: usize,
    heads: usize,
    dim: usize,
    out: &'a mut [f32],
    /// `[rows, C, L, L]`, key by query; or room for one block, reused by every block.
    probs: &'a mut [f32],
}

impl WithSimd for AttentionRows<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let (len, heads, dim) = (self.len, self.heads, self.dim);
        let (width, scale) = (3 * heads * dim, 1.0 / (dim as f32).sqrt());
        let (mut queries, mut outs) = (vec![0.0; dim * len], vec![0.0; dim * len]);
        let (mut max, mut total) = (vec![0.0; len], vec![0.0; len]);
        let kept = self.probs.len();
        for block in 0..self.out.len() / (len * dim) {
            let (b, c) = (block / heads, block % heads);
            let probs = &mut self.probs[block * len * len % kept..][..len * len];
            let qkv = &self.qkv[b * len * width..][..len * width];
            gather(qkv, width, c * dim, len, dim, &mut queries);
            for (s, column) in probs.chunks_exact_mut(len).enumerate() {
                column.fill(0.0);
                let key = &qkv[s * width + (heads + c) * dim..][..dim];
                for (k, query) in key.iter().zip(queries.chunks_exact(len)) {
                    add_scaled(column, k * scale, query);
                }
            }
            softmax_columns(probs, &mut max, &mut total);
            outs.fill(0.0);
            for (s, column) in probs.chunks_exact(len).enumerate() {
                let value = &qkv[s * width + (2 * heads + c) * dim..][..dim];
                for (v, out) in value.iter().zip(outs.chunks_exact_mut(len)) {
                    add_scaled(out, *v, column);
                }
            }
            let out = &mut self.out[b * len * heads * dim..][..len * heads * dim];
            scatter(&outs, heads * dim, c * dim, len, dim, out);
        }
    }
}

/// The backward of [`AttentionRows`]: with `P` a row of weights and `dP = dO V^T` its
/// gradient, the scores' gradient is `P (dP - P . dP)`, and those of q, k and v follow by the
/// rule of each product. Like the forward, it runs along the queries.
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
        let (mut queries, mut d_outs) = (vec![0.0; dim * len], vec![0.0; dim * len]);
        let mut d_queries = vec![0.0; dim * len];
        let (mut d_probs, mut mean, mut d_scores) =
            (vec![0.0; len * len], vec![0.0; len], vec![0.0; len]);
        for (block, probs) in self.probs.chunks_exact(len * len).enumerate() {
            let (b, c) = (block / heads, block % heads);
            let qkv = &self.qkv[b * len * width..][..len * width];
            let dout = &self.dout[b * len * heads * dim..][..len * heads * dim];
            let dqkv = &mut self.dqkv[b * len * width..][..len * width];
            gather(qkv, width, c * dim, len, dim, &mut queries);
            gather(dout, heads * dim, c * dim, len, dim, &mut d_outs);
            mean.fill(0.0);
            let columns = probs.chunks_exact(len).zip(d_probs.chunks_exact_mut(len));
            for (s, (column, d_column)) in columns.enumerate() {
                let value = &qkv[s * width + (2 * heads + c) * dim..][..dim];
                let d_value = &mut dqkv[s * width + (2 * heads + c) * dim..][..dim];
                d_column.fill(0.0);
                for ((v, dv), d_out) in value.iter().zip(d_value).zip(d_outs.chunks_exact(len)) {
                    add_scaled(d_column, *v, d_out);
                    *dv = dot(column, d_out);
                }
                for ((m, p), d) in mean.iter_mut().zip(column).zip(&*d_column) {
                    *m += p * d;
                }
            }
            d_queries.fill(0.0);
            let columns = probs.chunks_exact(len).zip(d_probs.chunks_exact(len));
            for (s, (column, d_column)) in columns.enumerate() {
                for (((ds, p), d), m) in d_scores.iter_mut().zip(column).zip(d_column).zip(&mean) {
                    *ds = p * (d - m) * scale;
                }
                let key = &qkv[s * width + (heads + c) * dim..][..dim];
                let d_key = &mut dqkv[s * width + (heads + c) * dim..][..dim];
                let per_unit = key.iter().zip(d_key).zip(queries.chunks_exact(len));
                for (((k, dk), query), d_query) in per_unit.zip(d_queries.chunks_exact_mut(len)) {
                    add_scaled(d_query, *k, &d_scores);
                    *dk = dot(&d_scores, query);
                }
            }
            scatter(&d_queries, width, c * dim, len, dim, dqkv);
        }
    }
}

/// The softmax of every row of a block kept transposed (`[L keys, L queries]`), in place,
/// through [`exp`]; `max` and `total` are scratch, a query wide.
#[inline(always)]
fn softmax_columns(block: &mut [f32], max: &mut [f32], total: &mut [f32]) {
    let len = max.len();
    max.fill(f32::NEG_INFINITY);
    for column in block.chunks_exact(len) {
        // A plain comparison rather than `f32::max`, whose NaN handling kept the lanes scalar.
        for (m, x) in max.iter_mut().zip(column) {
            if *x > *m {
                *m = *x;
            }
        }
    }
    total.fill(0.0);
    for column in block.chunks_exact_mut(len) {
        for ((x, m), t) in column.iter_mut().zip(&*max).zip(total.iter_mut()) {
            *x = exp(*x - m);
            *t += *x;
        }
    }
    for t in total.iter_mut() {
        *t = 1.0 / *t;
    }
    for column in block.chunks_exact_mut(len) {
        for (x, t) in column.iter_mut().zip(&*total) {
            *x *= t;
        }
    }
}
