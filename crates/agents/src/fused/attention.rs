//! Wide attention fused: per row and head, the scores, their softmax and the weighted values
//! computed a stripe of queries at a time, in vector lanes, with the stripe's scores in cache;
//! pieces of rows on every core.
//!
//! The weights are never kept: at long windows they are the bulk of the layer's memory
//! (`B C L^2` floats), and writing them out, faulting their pages in and reading them back
//! cost more than computing them twice. The forward keeps each query's softmax maximum and
//! normaliser, and its output; the backward recomputes each key's weights from those, bit for
//! bit, one key at a time.

use pulp::{Simd, WithSimd};

use burn::backend::Flex;
use burn::backend::flex::FlexTensor;
use burn::backend::ops::FloatTensorOps;

use super::simd::{dot, exp_nonpositive, vectorized_along};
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
        let mut stats = vec![0.0; if keep { 2 * rows * heads * len } else { 0 }];
        vectorized_along(
            len,
            AttentionRows {
                qkv: &values(&qkv),
                len,
                heads,
                dim,
                out: &mut out,
                stats: keep.then_some(&mut stats[..]),
            },
        );
        let out = tensor(out, [rows, len, heads * dim]);
        let tape = keep.then(|| AttentionTape {
            qkv,
            out: out.clone(),
            stats,
            heads,
        });
        (out, tape)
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
        vectorized_along(
            len,
            AttentionRowsBackward {
                qkv: &values(&tape.qkv),
                out: &values(&tape.out),
                stats: &tape.stats,
                dout: &values(&grad.narrow(0, start, rows)),
                len,
                heads: tape.heads,
                dim: width / (3 * tape.heads),
                dqkv: &mut dqkv,
            },
        );
        tensor(dqkv, [rows, len, width])
    });
    Flex::float_cat(pieces, 0)
}

/// What the backward pass of fused attention needs, for one piece of rows.
#[derive(Debug, Clone)]
pub(super) struct AttentionTape {
    /// `[rows, L, 3 C H]`.
    qkv: FlexTensor,
    /// The forward's output, `[rows, L, C H]`.
    out: FlexTensor,
    /// Per row, head and query: the maximum score, then the reciprocal of the softmax's
    /// normaliser; `[rows C, 2, L]`.
    stats: Vec<f32>,
    heads: usize,
}

/// `dim` units at `offset` of every position of `rows` (`len` rows `width` wide), laid out
/// `[H, L]` so that loops over the window's positions run along contiguous memory. Written
/// as iterators, a unit's column at a time: indexed, every move was a bounds check.
#[inline(always)]
fn gather(rows: &[f32], width: usize, offset: usize, len: usize, dim: usize, into: &mut [f32]) {
    for (i, lane) in into[..dim * len].chunks_exact_mut(len).enumerate() {
        let column = rows[offset + i..].iter().step_by(width);
        for (x, from) in lane.iter_mut().zip(column) {
            *x = *from;
        }
    }
}

/// The inverse of [`gather`]: `[H, L]` back into `dim` units at `offset` of every position.
#[inline(always)]
fn scatter(from: &[f32], width: usize, offset: usize, len: usize, dim: usize, rows: &mut [f32]) {
    for (i, lane) in from[..dim * len].chunks_exact(len).enumerate() {
        let column = rows[offset + i..].iter_mut().step_by(width);
        for (to, x) in column.zip(lane) {
            *to = *x;
        }
    }
}

/// `out = sum_r coefficients[r] rows[r]`, for rows as long as `out` laid one after another.
/// A stripe of lanes at a time, its sums held in registers through all the rows: each output
/// is stored once, where adding the rows one by one stored it once per row. The widest
/// stripe keeps 64 sums in flight along the rows (eight AVX2 vectors, four AVX-512 ones);
/// 16 lanes are one AVX-512 vector, a whole window of 16.
#[inline(always)]
fn combine(out: &mut [f32], coefficients: &[f32], rows: &[f32]) {
    let done = combine_stripes::<64>(out, coefficients, rows, 0);
    let done = combine_stripes::<32>(out, coefficients, rows, done);
    let done = combine_stripes::<16>(out, coefficients, rows, done);
    let done = combine_stripes::<8>(out, coefficients, rows, done);
    combine_stripes::<1>(out, coefficients, rows, done);
}

/// [`combine`] on the stripes of `S` lanes from `from` on; returns where they end.
#[inline(always)]
fn combine_stripes<const S: usize>(
    out: &mut [f32],
    coefficients: &[f32],
    rows: &[f32],
    from: usize,
) -> usize {
    let len = out.len();
    let mut j = from;
    while j + S <= len {
        let mut sums = [0.0f32; S];
        for (c, row) in coefficients.iter().zip(rows.chunks_exact(len)) {
            let row: &[f32; S] = row[j..j + S].try_into().expect("S wide");
            for (sum, x) in sums.iter_mut().zip(row) {
                *sum = c.mul_add(*x, *sum);
            }
        }
        out[j..j + S].copy_from_slice(&sums);
        j += S;
    }
    j
}

/// The forward of [`FusedOps::wide_attention`] for a piece of rows, a stripe of queries at a
/// time (their lanes side by side): a stripe's scores against every key stay in the first
/// levels of cache, where a whole block of them (`L x L`) did not, and each stripe's
/// softmax maxima, sums and weighted values stay in registers. The weighted values are
/// summed before they are divided by the softmax's normaliser, once per output rather than
/// once per weight.
struct AttentionRows<'a> {
    qkv: &'a [f32],
    len: usize,
    heads: usize,
    dim: usize,
    out: &'a mut [f32],
    /// Each block's softmax statistics, `[rows C, 2, L]`, when a tape is kept.
    stats: Option<&'a mut [f32]>,
}

impl WithSimd for AttentionRows<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(mut self, simd: S) {
        let (len, heads, dim) = (self.len, self.heads, self.dim);
        let width = 3 * heads * dim;
        let scale = 1.0 / (dim as f32).sqrt();
        let (mut queries, mut outs) = (vec![0.0; dim * len], vec![0.0; dim * len]);
        let (mut keys, mut values) = (vec![0.0; len * dim], vec![0.0; len * dim]);
        let (mut max, mut inverse_total) = (vec![0.0; len], vec![0.0; len]);
        let mut scratch = vec![0.0; len * STRIPE];
        for block in 0..self.out.len() / (len * dim) {
            let (b, c) = (block / heads, block % heads);
            let qkv = &self.qkv[b * len * width..][..len * width];
            gather(qkv, width, c * dim, len, dim, &mut queries);
            for ((key, value), row) in keys
                .chunks_exact_mut(dim)
                .zip(values.chunks_exact_mut(dim))
                .zip(qkv.chunks_exact(width))
            {
                for (k, x) in key.iter_mut().zip(&row[(heads + c) * dim..][..dim]) {
                    *k = x * scale;
                }
                value.copy_from_slice(&row[(2 * heads + c) * dim..][..dim]);
            }
            let mut one = Block {
                keys: &keys,
                values: &values,
                queries: &queries,
                outs: &mut outs,
                max: &mut max,
                inverse_total: &mut inverse_total,
                scratch: &mut scratch,
            };
            let done = one.attend::<S, STRIPE>(simd, 0);
            let done = one.attend::<S, 8>(simd, done);
            one.attend::<S, 1>(simd, done);
            if let Some(stats) = &mut self.stats {
                let (kept_max, kept_inverse) =
                    stats[block * 2 * len..][..2 * len].split_at_mut(len);
                kept_max.copy_from_slice(&max);
                kept_inverse.copy_from_slice(&inverse_total);
            }
            let out = &mut self.out[b * len * heads * dim..][..len * heads * dim];
            scatter(&outs, heads * dim, c * dim, len, dim, out);
        }
    }
}

/// The widest stripe of queries: one AVX-512 vector, whose scores against every key take
/// `64 L` bytes, within the first-level cache at windows of hundreds of frames.
const STRIPE: usize = 16;

/// One block (a row and head) of [`AttentionRows`]: keys (scaled) and values `[L, H]`,
/// queries and outputs `[H, L]`, the softmax's statistics per query (its maximum and the
/// reciprocal of its sum), and room for one stripe's scores.
struct Block<'a> {
    keys: &'a [f32],
    values: &'a [f32],
    queries: &'a [f32],
    outs: &'a mut [f32],
    max: &'a mut [f32],
    inverse_total: &'a mut [f32],
    scratch: &'a mut [f32],
}

impl Block<'_> {
    /// The stripes of `W` queries from `from` on; returns where they end.
    #[inline(always)]
    fn attend<S: Simd, const W: usize>(&mut self, simd: S, from: usize) -> usize {
        let (len, dim) = (self.max.len(), self.keys.len() / self.max.len());
        let mut j = from;
        while j + W <= len {
            let query = |i: usize| -> &[f32; W] {
                self.queries[i * len + j..][..W].try_into().expect("W wide")
            };
            let scratch = &mut self.scratch[..len * W];
            // The scores, key by key, and their maximum per query.
            let mut max = [f32::NEG_INFINITY; W];
            for (key, row) in self.keys.chunks_exact(dim).zip(scratch.chunks_exact_mut(W)) {
                let mut score = [0.0f32; W];
                for (i, k) in key.iter().enumerate() {
                    for (x, q) in score.iter_mut().zip(query(i)) {
                        *x = k.mul_add(*q, *x);
                    }
                }
                row.copy_from_slice(&score);
                max_lanes(simd, &mut max, &score);
            }
            // Their exponentials, and the sum per query.
            let mut total = [0.0f32; W];
            for row in scratch.chunks_exact_mut(W) {
                for ((x, m), t) in row.iter_mut().zip(&max).zip(total.iter_mut()) {
                    *x = weight(*x, *m);
                    *t += *x;
                }
            }
            let inverse = total.map(|t| 1.0 / t);
            // The values weighted by them, four units at a time so that four chains of sums
            // are in flight (then two, then one).
            let mut unit = 0;
            while unit + 4 <= dim {
                self.weighted::<W, 4>(unit, j, &inverse);
                unit += 4;
            }
            if unit + 2 <= dim {
                self.weighted::<W, 2>(unit, j, &inverse);
                unit += 2;
            }
            if unit < dim {
                self.weighted::<W, 1>(unit, j, &inverse);
            }
            self.max[j..j + W].copy_from_slice(&max);
            self.inverse_total[j..j + W].copy_from_slice(&inverse);
            j += W;
        }
        j
    }

    /// Outputs `unit..unit + U` of the stripe of `W` queries at `j`, from the weights in the
    /// scratch and the reciprocals of their sums.
    #[inline(always)]
    fn weighted<const W: usize, const U: usize>(
        &mut self,
        unit: usize,
        j: usize,
        inverse: &[f32; W],
    ) {
        let (len, dim) = (self.max.len(), self.keys.len() / self.max.len());
        let mut sums = [[0.0f32; W]; U];
        for (row, value) in self.scratch[..len * W]
            .chunks_exact(W)
            .zip(self.values.chunks_exact(dim))
        {
            for (sum, v) in sums.iter_mut().zip(&value[unit..unit + U]) {
                for (s, w) in sum.iter_mut().zip(row) {
                    *s = v.mul_add(*w, *s);
                }
            }
        }
        for (u, sum) in sums.iter().enumerate() {
            let out = &mut self.outs[(unit + u) * len + j..][..W];
            for ((o, s), t) in out.iter_mut().zip(sum).zip(inverse) {
                *o = s * t;
            }
        }
    }
}

/// The softmax's weight of a score before it is divided by the sum: `e^(x - max)`, zero where
/// it has vanished.
#[inline(always)]
fn weight(score: f32, max: f32) -> f32 {
    exp_nonpositive(score - max)
}

/// `max = max(max, x)` lane by lane, in the vector instruction: `f32::max`'s NaN handling
/// kept the lanes scalar, and a plain comparison compiled to a store masked by it, many
/// cycles on AMD's cores.
#[inline(always)]
fn max_lanes<S: Simd>(simd: S, max: &mut [f32], x: &[f32]) {
    let (max_lanes, max_tail) = S::as_mut_simd_f32s(max);
    let (x_lanes, x_tail) = S::as_simd_f32s(x);
    for (m, x) in max_lanes.iter_mut().zip(x_lanes) {
        *m = simd.max_f32s(*m, *x);
    }
    for (m, x) in max_tail.iter_mut().zip(x_tail) {
        if *x > *m {
            *m = *x;
        }
    }
}

/// The backward of [`AttentionRows`]: with `P` a row of weights and `dP = dO V^T` its
/// gradient, the scores' gradient is `P (dP - P . dP)`, and those of q, k and v follow by the
/// rule of each product. `P . dP` is `dO . O` per query, from the forward's output, so that
/// one pass over the keys does the rest: a key's column of weights and of their gradient is
/// computed, used and dropped while it is in the first-level cache. Like the forward, it runs
/// along the queries.
struct AttentionRowsBackward<'a> {
    qkv: &'a [f32],
    out: &'a [f32],
    stats: &'a [f32],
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
        let [mut queries, mut outs, mut d_outs, mut d_queries] =
            [(); 4].map(|_| vec![0.0; dim * len]);
        // `delta`: `P . dP` per query, as `dO . O` (FlashAttention's D).
        let [mut weights, mut d_weights, mut delta] = [(); 3].map(|_| vec![0.0; len]);
        let mut scaled = vec![0.0; dim];
        for (block, stats) in self.stats.chunks_exact(2 * len).enumerate() {
            let (b, c) = (block / heads, block % heads);
            let qkv = &self.qkv[b * len * width..][..len * width];
            let out = &self.out[b * len * heads * dim..][..len * heads * dim];
            let dout = &self.dout[b * len * heads * dim..][..len * heads * dim];
            let dqkv = &mut self.dqkv[b * len * width..][..len * width];
            gather(qkv, width, c * dim, len, dim, &mut queries);
            gather(out, heads * dim, c * dim, len, dim, &mut outs);
            gather(dout, heads * dim, c * dim, len, dim, &mut d_outs);
            delta.fill(0.0);
            for (o, d) in outs.chunks_exact(len).zip(d_outs.chunks_exact(len)) {
                for ((m, o), d) in delta.iter_mut().zip(o).zip(d) {
                    *m = o.mul_add(*d, *m);
                }
            }
            d_queries.fill(0.0);
            let (max, inverse_total) = stats.split_at(len);
            for (s, row) in qkv.chunks_exact(width).enumerate() {
                let key = &row[(heads + c) * dim..][..dim];
                let value = &row[(2 * heads + c) * dim..][..dim];
                // The forward's weights again, by the same operations in the same order.
                for (k, x) in scaled.iter_mut().zip(key) {
                    *k = x * scale;
                }
                combine(&mut weights, &scaled, &queries);
                for ((x, m), t) in weights.iter_mut().zip(max).zip(inverse_total) {
                    *x = weight(*x, *m) * t;
                }
                // dP, then dV; dS in place of dP, then dK and dQ.
                combine(&mut d_weights, value, &d_outs);
                let d_row = &mut dqkv[s * width..][..width];
                let d_value = &mut d_row[(2 * heads + c) * dim..][..dim];
                for (dv, d_out) in d_value.iter_mut().zip(d_outs.chunks_exact(len)) {
                    *dv = dot(&weights, d_out);
                }
                for ((ds, p), m) in d_weights.iter_mut().zip(&weights).zip(&delta) {
                    *ds = p * (*ds - m) * scale;
                }
                let d_key = &mut d_row[(heads + c) * dim..][..dim];
                for (dk, query) in d_key.iter_mut().zip(queries.chunks_exact(len)) {
                    *dk = dot(&d_weights, query);
                }
                for (d_query, k) in d_queries.chunks_exact_mut(len).zip(key) {
                    for (dq, ds) in d_query.iter_mut().zip(&d_weights) {
                        *dq = k.mul_add(*ds, *dq);
                    }
                }
            }
            scatter(&d_queries, width, c * dim, len, dim, dqkv);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::simd::vectorized_or_scalar;
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The forward's output and statistics and the backward's gradient of `qkv`, for `rows`
    /// rows, lane by lane in scalar code or in the vector instructions the kernels run with.
    fn attention(scalar: bool, rows: usize, len: usize, heads: usize, dim: usize) -> [Vec<f32>; 3] {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(len as u64);
        let mut random =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-2.0..2.0)).collect() };
        let (qkv, dout) = (
            random(rows * len * 3 * heads * dim),
            random(rows * len * heads * dim),
        );
        let (mut out, mut stats) = (vec![0.0; dout.len()], vec![0.0; 2 * rows * heads * len]);
        let kernel = AttentionRows {
            qkv: &qkv,
            len,
            heads,
            dim,
            out: &mut out,
            stats: Some(&mut stats),
        };
        vectorized_or_scalar(scalar, len, kernel);
        let mut dqkv = vec![0.0; qkv.len()];
        let kernel = AttentionRowsBackward {
            qkv: &qkv,
            out: &out,
            stats: &stats,
            dout: &dout,
            len,
            heads,
            dim,
            dqkv: &mut dqkv,
        };
        vectorized_or_scalar(scalar, len, kernel);
        [out, stats, dqkv]
    }

    #[test]
    fn every_instruction_set_gives_the_scalar_codes_bits() {
        // 16, 48 and 80 run under AVX-512 where the CPU has it, 40 and 41 under AVX2: 80 takes
        // `combine`'s stripes of 64 and 16, 40 those of 32 and 8, and 41 leaves one query to
        // the stripes of one and to the scalar tails; heads 5 wide take the values four units
        // at a time, then one.
        for (len, dim) in [(16, 3), (40, 3), (41, 5), (48, 5), (80, 3)] {
            let scalar = attention(true, 2, len, 2, dim);
            let vector = attention(false, 2, len, 2, dim);
            for (what, (s, v)) in ["output", "statistics", "gradient"]
                .iter()
                .zip(scalar.iter().zip(&vector))
            {
                let bits = |x: &[f32]| x.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(s), bits(v), "{what} at L = {len}");
                assert!(
                    s.iter().any(|x| *x != 0.0),
                    "{what} at L = {len} is not all zeros"
                );
            }
        }
    }
}
