//! Wide attention fused: per row and head, the scores, their softmax and the weighted values
//! in one pass over a block of weights that stays in cache; pieces of rows on every core.
//! Every loop runs along the window's queries, in vector lanes.
//!
//! The weights are never kept whole: at long windows they are the bulk of the layer's memory
//! (`B C L^2` floats), and writing them out, faulting their pages in and reading them back
//! cost more than computing them twice. The forward keeps each query's softmax maximum and
//! normaliser; the backward recomputes each block of weights from those, bit for bit.

use pulp::{Simd, WithSimd};

use burn::backend::Flex;
use burn::backend::flex::FlexTensor;
use burn::backend::ops::FloatTensorOps;

use super::simd::{dot, exp_nonpositive, flush_vanished, vectorized_along};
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
        let tape = keep.then(|| AttentionTape { qkv, stats, heads });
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
        vectorized_along(
            len,
            AttentionRowsBackward {
                qkv: &values(&tape.qkv),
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
/// stripe keeps eight vectors of sums in flight along chains of hundreds of rows; 16 lanes
/// are one AVX-512 vector, a whole window of 16.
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

/// One block's scores, key by query (`L x L`): `block[s] = scale k_s . q` for the queries
/// gathered `[H, L]`, the keys `H` wide at the start of every `width` of `keys`; `scaled` is
/// scratch, a key wide.
#[inline(always)]
fn scores(block: &mut [f32], keys: &[f32], width: usize, queries: &[f32], scaled: &mut [f32]) {
    let dim = scaled.len();
    let scale = 1.0 / (dim as f32).sqrt();
    let len = queries.len() / dim;
    for (s, column) in block.chunks_exact_mut(len).enumerate() {
        for (c, k) in scaled.iter_mut().zip(&keys[s * width..][..dim]) {
            *c = k * scale;
        }
        combine(column, scaled, queries);
    }
}

/// The forward of [`FusedOps::wide_attention`] for a piece of rows. Every block of weights is
/// laid out transposed, a column of queries per key, so that each pass runs along the
/// queries: the softmax's maxima and sums are then elementwise across columns, with no sum
/// across lanes. (Row by row, at heads 3 wide, merging lanes took more time than multiplying.)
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
        let [mut queries, mut values, mut outs] = [(); 3].map(|_| vec![0.0; dim * len]);
        let (mut probs, mut scaled) = (vec![0.0; len * len], vec![0.0; dim]);
        let (mut max, mut total) = (vec![0.0; len], vec![0.0; len]);
        for block in 0..self.out.len() / (len * dim) {
            let (b, c) = (block / heads, block % heads);
            let qkv = &self.qkv[b * len * width..][..len * width];
            gather(qkv, width, c * dim, len, dim, &mut queries);
            scores(
                &mut probs,
                &qkv[(heads + c) * dim..],
                width,
                &queries,
                &mut scaled,
            );
            softmax_columns(simd, &mut probs, &mut max, &mut total);
            if let Some(stats) = &mut self.stats {
                let (kept_max, kept_total) = stats[block * 2 * len..][..2 * len].split_at_mut(len);
                kept_max.copy_from_slice(&max);
                kept_total.copy_from_slice(&total);
            }
            gather(qkv, width, (2 * heads + c) * dim, len, dim, &mut values);
            for (out, value) in outs.chunks_exact_mut(len).zip(values.chunks_exact(len)) {
                combine(out, value, &probs);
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
        let [mut queries, mut keys, mut d_outs, mut d_queries] =
            [(); 4].map(|_| vec![0.0; dim * len]);
        let (mut probs, mut d_scores) = (vec![0.0; len * len], vec![0.0; len * len]);
        let (mut mean, mut scaled) = (vec![0.0; len], vec![0.0; dim]);
        for (block, stats) in self.stats.chunks_exact(2 * len).enumerate() {
            let (b, c) = (block / heads, block % heads);
            let qkv = &self.qkv[b * len * width..][..len * width];
            let dout = &self.dout[b * len * heads * dim..][..len * heads * dim];
            let dqkv = &mut self.dqkv[b * len * width..][..len * width];
            gather(qkv, width, c * dim, len, dim, &mut queries);
            gather(qkv, width, (heads + c) * dim, len, dim, &mut keys);
            gather(dout, heads * dim, c * dim, len, dim, &mut d_outs);
            // The forward's weights again, by the same operations in the same order.
            scores(
                &mut probs,
                &qkv[(heads + c) * dim..],
                width,
                &queries,
                &mut scaled,
            );
            let (max, total) = stats.split_at(len);
            for column in probs.chunks_exact_mut(len) {
                for ((x, m), t) in column.iter_mut().zip(max).zip(total) {
                    *x = flush_vanished(exp_nonpositive(*x - m) * t);
                }
            }
            // dP, dV, and P . dP per query.
            mean.fill(0.0);
            let columns = probs.chunks_exact(len).zip(d_scores.chunks_exact_mut(len));
            for (s, (column, d_column)) in columns.enumerate() {
                let value = &qkv[s * width + (2 * heads + c) * dim..][..dim];
                combine(d_column, value, &d_outs);
                let d_value = &mut dqkv[s * width + (2 * heads + c) * dim..][..dim];
                for (dv, d_out) in d_value.iter_mut().zip(d_outs.chunks_exact(len)) {
                    *dv = dot(column, d_out);
                }
                for ((m, p), d) in mean.iter_mut().zip(column).zip(&*d_column) {
                    *m = p.mul_add(*d, *m);
                }
            }
            // dS in place of dP, then dK and dQ.
            let columns = probs.chunks_exact(len).zip(d_scores.chunks_exact_mut(len));
            for (s, (column, d_column)) in columns.enumerate() {
                for ((ds, p), m) in d_column.iter_mut().zip(column).zip(&mean) {
                    *ds = p * (*ds - m) * scale;
                }
                let d_key = &mut dqkv[s * width + (heads + c) * dim..][..dim];
                for (dk, query) in d_key.iter_mut().zip(queries.chunks_exact(len)) {
                    *dk = dot(d_column, query);
                }
            }
            for (d_query, key) in d_queries.chunks_exact_mut(len).zip(keys.chunks_exact(len)) {
                combine(d_query, key, &d_scores);
            }
            scatter(&d_queries, width, c * dim, len, dim, dqkv);
        }
    }
}

/// The softmax of every row of a block kept transposed (`[L keys, L queries]`), in place,
/// through [`exp_nonpositive`]; leaves each query's maximum score in `max` and the reciprocal
/// of its sum of exponentials in `total`.
#[inline(always)]
fn softmax_columns<S: Simd>(simd: S, block: &mut [f32], max: &mut [f32], total: &mut [f32]) {
    let len = max.len();
    max.fill(f32::NEG_INFINITY);
    for column in block.chunks_exact(len) {
        // The vector instruction spelled out: `f32::max`'s NaN handling kept the lanes scalar,
        // and a plain comparison compiled to a store masked by it, many cycles on AMD's cores.
        let (max_lanes, max_tail) = S::as_mut_simd_f32s(max);
        let (column_lanes, column_tail) = S::as_simd_f32s(column);
        for (m, x) in max_lanes.iter_mut().zip(column_lanes) {
            *m = simd.max_f32s(*m, *x);
        }
        for (m, x) in max_tail.iter_mut().zip(column_tail) {
            if *x > *m {
                *m = *x;
            }
        }
    }
    total.fill(0.0);
    for column in block.chunks_exact_mut(len) {
        for ((x, m), t) in column.iter_mut().zip(&*max).zip(total.iter_mut()) {
            *x = exp_nonpositive(*x - m);
            *t += *x;
        }
    }
    for t in total.iter_mut() {
        *t = 1.0 / *t;
    }
    // Weights that have vanished are zero, so that neither pass multiplies subnormals.
    for column in block.chunks_exact_mut(len) {
        for (x, t) in column.iter_mut().zip(&*total) {
            *x = flush_vanished(*x * t);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn run<K: WithSimd>(scalar: bool, len: usize, kernel: K) -> K::Output {
        if scalar {
            pulp::Simd::vectorize(pulp::Scalar::new(), kernel)
        } else {
            vectorized_along(len, kernel)
        }
    }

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
        run(scalar, len, kernel);
        let mut dqkv = vec![0.0; qkv.len()];
        let kernel = AttentionRowsBackward {
            qkv: &qkv,
            stats: &stats,
            dout: &dout,
            len,
            heads,
            dim,
            dqkv: &mut dqkv,
        };
        run(scalar, len, kernel);
        [out, stats, dqkv]
    }

    #[test]
    fn every_instruction_set_gives_the_scalar_codes_bits() {
        // 16, 48 and 80 run under AVX-512 where the CPU has it, 40 (a remainder of 8) under
        // AVX2; 80 takes every width of `combine`'s stripes.
        for len in [16, 40, 48, 80] {
            let scalar = attention(true, 2, len, 2, 3);
            let vector = attention(false, 2, len, 2, 3);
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
