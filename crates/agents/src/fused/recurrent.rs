//! Recurrent layers fused: the whole sequence as one operation with backpropagation through
//! time written out. One driver runs either cell ([`GruCell`], [`LstmCell`]): the input
//! projection of every step in one matmul, one `h W_h` matmul per step, the cell's arithmetic in
//! one SIMD pass per step, and the weight gradients of all steps in one matmul each.

use std::fmt::Debug;
use std::marker::PhantomData;

use pulp::{Simd, WithSimd};

use burn::backend::Flex;
use burn::backend::flex::FlexTensor;
use burn::backend::ops::FloatTensorOps;
use burn::prelude::Shape;

use super::simd::{Lanes, flush_vanished, map_lanes, part, sigmoid, tanh, vectorized_along};
use super::{PIECE_ROWS, dims3, in_pieces, tensor, values};

/// The arithmetic of one step of a recurrent cell, for one row of `H` units, in the vectors of
/// the instruction set `S` the caller is compiled for. The projections `gx = x W_x` and
/// `gh = h W_h` come without their biases, `GATES` blocks of `H` each.
pub(super) trait Cell: Copy + Debug + Send + Sync + 'static {
    /// Blocks of the projections.
    const GATES: usize;
    /// Values per unit the backward pass needs from a step.
    const SAVED: usize;
    /// Whether the cell carries a state besides `h` (the LSTM's `c`); without one, `c` and
    /// `next_c` are empty.
    const CELL_STATE: bool;

    /// `next_h` (and `next_c`) from the projections and the state; with `KEEP`, what the
    /// backward pass needs into `saved`.
    fn forward<S: Simd, const KEEP: bool>(
        rows: Projections<'_>,
        h: &[f32],
        c: &[f32],
        next_h: &mut [f32],
        next_c: &mut [f32],
        saved: &mut [f32],
    );

    /// From the gradients `dh` and `dc` of the step's outputs: the gradients of the
    /// projections' pre-activations (`dgx`, `dgh`) and the parts of the previous state's
    /// gradients that do not pass through `W_h` (`carried_h`, `carried_c`).
    #[allow(clippy::too_many_arguments)]
    fn backward<S: Simd>(
        saved: &[f32],
        h: &[f32],
        dh: &[f32],
        dc: &[f32],
        dgx: &mut [f32],
        dgh: &mut [f32],
        carried_h: &mut [f32],
        carried_c: &mut [f32],
    );
}

/// One row's projections and the biases.
#[derive(Clone, Copy)]
pub(super) struct Projections<'a> {
    gx: &'a [f32],
    b_x: &'a [f32],
    gh: &'a [f32],
    b_h: &'a [f32],
}

impl<'a> Projections<'a> {
    /// Gate `k`'s x part, its bias, its hidden part and its bias, for `n` units.
    #[inline(always)]
    fn gate(&self, k: usize, n: usize) -> [&'a [f32]; 4] {
        [self.gx, self.b_x, self.gh, self.b_h].map(|v| part(v, k, n))
    }
}

/// The GRU of Burn's default (and cuDNN's): reset gate after the hidden matmul, gates in the
/// order reset, update, new. `h' = (1 - z) n + z h`, `r, z = sigmoid(x + h parts)`,
/// `n = tanh(x_n + r (W_hn h + b_hn))`.
#[derive(Debug, Clone, Copy)]
pub(super) struct GruCell;

impl Cell for GruCell {
    const GATES: usize = 3;
    const SAVED: usize = 4;
    const CELL_STATE: bool = false;

    #[inline(always)]
    fn forward<S: Simd, const KEEP: bool>(
        p: Projections<'_>,
        h: &[f32],
        _: &[f32],
        next_h: &mut [f32],
        _: &mut [f32],
        saved: &mut [f32],
    ) {
        let n = h.len();
        let [[xr, bxr, hr, bhr], [xz, bxz, hz, bhz], [xn, bxn, hn, bhn]] =
            [0, 1, 2].map(|k| p.gate(k, n));
        let inputs = [xr, bxr, hr, bhr, xz, bxz, hz, bhz, xn, bxn, hn, bhn, h];
        if KEEP {
            let [sr, sz, sc, shn] = split4(saved, n);
            map_lanes::<S, GruStep, 13, 5>(inputs, [next_h, sr, sz, sc, shn]);
        } else {
            map_lanes::<S, GruStepOutput, 13, 1>(inputs, [next_h]);
        }
    }

    #[inline(always)]
    fn backward<S: Simd>(
        saved: &[f32],
        h: &[f32],
        dh: &[f32],
        _: &[f32],
        dgx: &mut [f32],
        dgh: &mut [f32],
        carried_h: &mut [f32],
        _: &mut [f32],
    ) {
        let n = h.len();
        let saved = [0, 1, 2, 3].map(|k| part(saved, k, n));
        let [sr, sz, sc, shn] = saved;
        let [dxr, dxz, dxn] = split3(dgx, n);
        let [dhr, dhz, dhn] = split3(dgh, n);
        let outputs = [dxr, dxz, dxn, dhr, dhz, dhn, carried_h];
        map_lanes::<S, GruStepBackward, 6, 7>([sr, sz, sc, shn, h, dh], outputs);
    }
}

// The cells' arithmetic per unit, for `map_lanes`.

/// `h'`, then `r, z, n` and the hidden part of `n`.
struct GruStep;

impl Lanes<13, 5> for GruStep {
    #[inline(always)]
    fn apply([xr, bxr, hr, bhr, xz, bxz, hz, bhz, xn, bxn, hn, bhn, h]: [f32; 13]) -> [f32; 5] {
        let r = sigmoid(xr + bxr + hr + bhr);
        let z = sigmoid(xz + bxz + hz + bhz);
        let hidden_n = hn + bhn;
        let c = tanh(xn + bxn + r * hidden_n);
        [(1.0 - z) * c + z * h, r, z, c, hidden_n]
    }
}

struct GruStepOutput;

impl Lanes<13, 1> for GruStepOutput {
    #[inline(always)]
    fn apply(x: [f32; 13]) -> [f32; 1] {
        [GruStep::apply(x)[0]]
    }
}

/// The x- and hidden-side pre-activation gradients of `r, z, n` and the carried `dh z`.
struct GruStepBackward;

impl Lanes<6, 7> for GruStepBackward {
    #[inline(always)]
    fn apply([r, z, c, hidden_n, h, g]: [f32; 6]) -> [f32; 7] {
        let dc = g * (1.0 - z) * (1.0 - c * c);
        let dr = dc * hidden_n * r * (1.0 - r);
        let dz = g * (h - c) * z * (1.0 - z);
        [dr, dz, dc, dr, dz, dc * r, g * z].map(flush_vanished)
    }
}

/// `h'` and `c'`, then `i, f, o, g`, `c` and `tanh c'`.
struct LstmStep;

impl Lanes<17, 8> for LstmStep {
    #[inline(always)]
    fn apply(
        [
            xi,
            bxi,
            hi,
            bhi,
            xf,
            bxf,
            hf,
            bhf,
            xo,
            bxo,
            ho,
            bho,
            xg,
            bxg,
            hg,
            bhg,
            c,
        ]: [f32; 17],
    ) -> [f32; 8] {
        let i = sigmoid(xi + bxi + hi + bhi);
        let f = sigmoid(xf + bxf + hf + bhf);
        let o = sigmoid(xo + bxo + ho + bho);
        let g = tanh(xg + bxg + hg + bhg);
        let next_c = f * c + i * g;
        let tc = tanh(next_c);
        [o * tc, next_c, i, f, o, g, c, tc]
    }
}

struct LstmStepOutput;

impl Lanes<17, 2> for LstmStepOutput {
    #[inline(always)]
    fn apply(x: [f32; 17]) -> [f32; 2] {
        let [h, c, ..] = LstmStep::apply(x);
        [h, c]
    }
}

/// The pre-activation gradients of `i, f, o, g` and the carried `dc f`.
struct LstmStepBackward;

impl Lanes<8, 5> for LstmStepBackward {
    #[inline(always)]
    fn apply([i, f, o, g, c, tc, dh, dc]: [f32; 8]) -> [f32; 5] {
        let dct = dc + dh * o * (1.0 - tc * tc);
        let da_i = dct * g * i * (1.0 - i);
        let da_f = dct * c * f * (1.0 - f);
        let da_o = dh * tc * o * (1.0 - o);
        let da_g = dct * i * (1.0 - g * g);
        [da_i, da_f, da_o, da_g, dct * f].map(flush_vanished)
    }
}

/// Burn's LSTM (no peepholes, separate forget gate, no clipping), gates in the order input,
/// forget, output, cell: `c' = f c + i g`, `h' = o tanh(c')`.
#[derive(Debug, Clone, Copy)]
pub(super) struct LstmCell;

impl Cell for LstmCell {
    const GATES: usize = 4;
    const SAVED: usize = 6;
    const CELL_STATE: bool = true;

    #[inline(always)]
    fn forward<S: Simd, const KEEP: bool>(
        p: Projections<'_>,
        h: &[f32],
        c: &[f32],
        next_h: &mut [f32],
        next_c: &mut [f32],
        saved: &mut [f32],
    ) {
        let n = h.len();
        let [
            [xi, bxi, hi, bhi],
            [xf, bxf, hf, bhf],
            [xo, bxo, ho, bho],
            [xg, bxg, hg, bhg],
        ] = [0, 1, 2, 3].map(|k| p.gate(k, n));
        let inputs = [
            xi, bxi, hi, bhi, xf, bxf, hf, bhf, xo, bxo, ho, bho, xg, bxg, hg, bhg, c,
        ];
        if KEEP {
            let (first, rest) = saved[..6 * n].split_at_mut(4 * n);
            let [si, sf, so, sg] = split4(first, n);
            let (sc, stc) = rest.split_at_mut(n);
            map_lanes::<S, LstmStep, 17, 8>(inputs, [next_h, next_c, si, sf, so, sg, sc, stc]);
        } else {
            map_lanes::<S, LstmStepOutput, 17, 2>(inputs, [next_h, next_c]);
        }
    }

    #[inline(always)]
    fn backward<S: Simd>(
        saved: &[f32],
        _: &[f32],
        dh: &[f32],
        dc: &[f32],
        dgx: &mut [f32],
        dgh: &mut [f32],
        carried_h: &mut [f32],
        carried_c: &mut [f32],
    ) {
        let n = dh.len();
        let [si, sf, so, sg, sc, stc] = [0, 1, 2, 3, 4, 5].map(|k| part(saved, k, n));
        let [dxi, dxf, dxo, dxg] = split4(dgx, n);
        let outputs = [dxi, dxf, dxo, dxg, carried_c];
        map_lanes::<S, LstmStepBackward, 8, 5>([si, sf, so, sg, sc, stc, dh, dc], outputs);
        // The hidden side's pre-activations are the x side's: the two projections are summed.
        dgh[..4 * n].copy_from_slice(&dgx[..4 * n]);
        // `h` reaches the next step only through `W_h`.
        carried_h[..n].fill(0.0);
    }
}

fn split3(v: &mut [f32], n: usize) -> [&mut [f32]; 3] {
    let (a, rest) = v[..3 * n].split_at_mut(n);
    let (b, c) = rest.split_at_mut(n);
    [a, b, c]
}

fn split4(v: &mut [f32], n: usize) -> [&mut [f32]; 4] {
    let (a, rest) = v[..4 * n].split_at_mut(n);
    let [b, c, d] = split3(rest, n);
    [a, b, c, d]
}

/// The last `h` of a `C` layer over every row of `x`, and the tapes of its pieces when `keep`.
pub(super) fn forward<C: Cell>(
    x: &FlexTensor,
    w_x: &FlexTensor,
    b_x: &FlexTensor,
    w_h: &FlexTensor,
    b_h: &FlexTensor,
    keep: bool,
) -> (FlexTensor, Vec<Tape<C>>) {
    let [batch, len, _] = dims3(x);
    let hidden = w_h.layout().shape()[0];
    let size = batch * len * hidden * C::GATES * hidden;
    let pieces = in_pieces(batch, size, |start, rows| {
        let x = x.narrow(0, start, rows);
        Tape::<C>::run(x, w_x.clone(), b_x, w_h.clone(), b_h, keep)
    });
    let (lasts, tapes): (Vec<_>, Vec<_>) = pieces.into_iter().unzip();
    (
        Flex::float_cat(lasts, 0),
        tapes.into_iter().flatten().collect(),
    )
}

/// The gradients of x, W_x, b_x, W_h and b_h from the tapes of [`forward`] and the gradient of
/// its output (x's only when `wants_x`). The pieces' weight gradients are summed in order.
pub(super) fn backward<C: Cell>(
    tapes: &[Tape<C>],
    grad: &FlexTensor,
    wants_x: bool,
) -> [Option<FlexTensor>; 5] {
    let [batch, hidden] = [0, 1].map(|d| grad.layout().shape()[d]);
    let size = batch * tapes.first().map_or(0, |t| t.len) * hidden * C::GATES * hidden;
    let pieces = in_pieces(batch, size, |start, rows| {
        tapes[start / PIECE_ROWS].backward(grad.narrow(0, start, rows), wants_x)
    });
    let mut pieces = pieces.into_iter();
    let mut total = pieces.next().expect("a batch has rows");
    let mut dx = vec![total[0].take()];
    for piece in pieces {
        let [piece_dx, rest @ ..] = piece;
        dx.push(piece_dx);
        for (sum, part) in total[1..].iter_mut().zip(rest) {
            *sum = sum.take().zip(part).map(|(a, b)| Flex::float_add(a, b));
        }
    }
    total[0] = dx
        .into_iter()
        .collect::<Option<Vec<_>>>()
        .map(|dx| Flex::float_cat(dx, 0));
    total
}

/// What the backward pass of a fused recurrent layer needs from its forward pass, for one
/// piece of rows.
#[derive(Debug, Clone)]
pub(super) struct Tape<C> {
    /// `[B L, D]`, rows in (batch, step) order.
    x: FlexTensor,
    w_x: FlexTensor,
    w_h: FlexTensor,
    batch: usize,
    len: usize,
    hidden: usize,
    /// The `h` entering each step, `[L B, H]` (`h_0 = 0` first).
    states: FlexTensor,
    /// Per step and row, what [`Cell::forward`] saved, `[L B, SAVED H]`.
    saved: FlexTensor,
    cell: PhantomData<C>,
}

impl<C: Cell> Tape<C> {
    /// The last `h`, and the tape when `keep`.
    fn run(
        x: FlexTensor,
        w_x: FlexTensor,
        b_x: &FlexTensor,
        w_h: FlexTensor,
        b_h: &FlexTensor,
        keep: bool,
    ) -> (FlexTensor, Option<Self>) {
        let [batch, len, dim] = dims3(&x);
        let hidden = w_h.layout().shape()[0];
        let (rows, width) = (batch * hidden, C::GATES * hidden);
        let cells = if C::CELL_STATE { rows } else { 0 };
        let x = Flex::float_reshape(x, Shape::new([batch * len, dim]));
        let gx = Flex::float_matmul(x.clone(), w_x.clone());
        let (gx, b_x, b_h) = (values(&gx), values(b_x), values(b_h));
        let mut states = Vec::with_capacity(if keep { len * rows } else { 0 });
        let mut saved = vec![0.0; if keep { len * rows * C::SAVED } else { 0 }];
        let mut h = tensor(vec![0.0; rows], [batch, hidden]);
        let mut c = vec![0.0; cells];
        for t in 0..len {
            let gh = Flex::float_matmul(h.clone(), w_h.clone());
            let (gh, h_now) = (values(&gh), values(&h));
            if keep {
                states.extend_from_slice(&h_now);
            }
            let (mut next_h, mut next_c) = (vec![0.0; rows], vec![0.0; cells]);
            let step_saved = rows * C::SAVED;
            vectorized_along(
                hidden,
                ForwardStep::<C> {
                    hidden,
                    len,
                    t,
                    gx: &gx,
                    b_x: &b_x,
                    gh: &gh[..batch * width],
                    b_h: &b_h,
                    h: &h_now,
                    c: &c,
                    next_h: &mut next_h,
                    next_c: &mut next_c,
                    saved: keep.then(|| &mut saved[t * step_saved..][..step_saved]),
                    cell: PhantomData,
                },
            );
            h = tensor(next_h, [batch, hidden]);
            c = next_c;
        }
        let tape = keep.then(|| Self {
            x,
            w_x,
            w_h,
            batch,
            len,
            hidden,
            states: tensor(states, [len * batch, hidden]),
            saved: tensor(saved, [len * batch, C::SAVED * hidden]),
            cell: PhantomData,
        });
        (h, tape)
    }

    /// The gradients of x, W_x, b_x, W_h and b_h given that of the last `h`.
    fn backward(&self, grad: FlexTensor, wants_x: bool) -> [Option<FlexTensor>; 5] {
        let (batch, len, hidden) = (self.batch, self.len, self.hidden);
        let (rows, width) = (batch * hidden, C::GATES * hidden);
        let cells = if C::CELL_STATE { rows } else { 0 };
        let w_h_t = Flex::float_transpose(self.w_h.clone());
        // Pre-activation gradients: x side in (batch, step) row order like x, hidden side in
        // (step, batch) order like the states.
        let mut dgx = vec![0.0; batch * len * width];
        let mut dgh = vec![0.0; len * batch * width];
        let (mut dh, mut dc) = (values(&grad).to_vec(), vec![0.0; cells]);
        let (states, saved) = (values(&self.states), values(&self.saved));
        for t in (0..len).rev() {
            let (mut carried_h, mut carried_c) = (vec![0.0; rows], vec![0.0; cells]);
            let step_saved = rows * C::SAVED;
            let step_dgh = &mut dgh[t * batch * width..][..batch * width];
            vectorized_along(
                hidden,
                BackwardStep::<C> {
                    hidden,
                    len,
                    t,
                    saved: &saved[t * step_saved..][..step_saved],
                    h: &states[t * rows..][..rows],
                    dh: &dh,
                    dc: &dc,
                    dgx: &mut dgx,
                    dgh: step_dgh,
                    carried_h: &mut carried_h,
                    carried_c: &mut carried_c,
                    cell: PhantomData,
                },
            );
            if t > 0 {
                let step = tensor(step_dgh.to_vec(), [batch, width]);
                let through = Flex::float_matmul(step, w_h_t.clone());
                for (c, g) in carried_h.iter_mut().zip(values(&through).iter()) {
                    *c += g;
                }
            }
            (dh, dc) = (carried_h, carried_c);
        }
        let dgx = tensor(dgx, [batch * len, width]);
        let dgh = tensor(dgh, [len * batch, width]);
        let column_sums = |t: &FlexTensor| {
            Flex::float_reshape(Flex::float_sum_dim(t.clone(), 0), Shape::new([width]))
        };
        let dx = wants_x.then(|| {
            let dim = self.w_x.layout().shape()[0];
            let dx = Flex::float_matmul(dgx.clone(), Flex::float_transpose(self.w_x.clone()));
            Flex::float_reshape(dx, Shape::new([batch, len, dim]))
        });
        let dw_x = Flex::float_matmul(Flex::float_transpose(self.x.clone()), dgx.clone());
        let dw_h = Flex::float_matmul(Flex::float_transpose(self.states.clone()), dgh.clone());
        [
            dx,
            Some(dw_x),
            Some(column_sums(&dgx)),
            Some(dw_h),
            Some(column_sums(&dgh)),
        ]
    }
}

/// The cell arithmetic of forward step `t` over every row, in AVX-512 where the CPU has it and
/// the units fill its vectors, else as [`super::simd::vectorized`] picks (the cell is inlined
/// into `with_simd`, which pulp compiles per instruction set).
struct ForwardStep<'a, C> {
    hidden: usize,
    len: usize,
    t: usize,
    /// Every step's input projection, `[B L, GATES H]`.
    gx: &'a [f32],
    b_x: &'a [f32],
    /// This step's hidden projection, `[B, GATES H]`.
    gh: &'a [f32],
    b_h: &'a [f32],
    h: &'a [f32],
    c: &'a [f32],
    next_h: &'a mut [f32],
    next_c: &'a mut [f32],
    /// This step's part of the tape, `[B, SAVED H]`, when one is kept.
    saved: Option<&'a mut [f32]>,
    cell: PhantomData<C>,
}

impl<C: Cell> WithSimd for ForwardStep<'_, C> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(mut self, _: S) {
        let n = self.hidden;
        let (width, cw) = (C::GATES * n, if C::CELL_STATE { n } else { 0 });
        for b in 0..self.h.len() / n {
            let rows = Projections {
                gx: &self.gx[(b * self.len + self.t) * width..][..width],
                b_x: self.b_x,
                gh: &self.gh[b * width..][..width],
                b_h: self.b_h,
            };
            let h = &self.h[b * n..][..n];
            let c = &self.c[b * cw..][..cw];
            let next_h = &mut self.next_h[b * n..][..n];
            let next_c = &mut self.next_c[b * cw..][..cw];
            match &mut self.saved {
                Some(saved) => {
                    let saved = &mut saved[b * C::SAVED * n..][..C::SAVED * n];
                    C::forward::<S, true>(rows, h, c, next_h, next_c, saved);
                }
                None => C::forward::<S, false>(rows, h, c, next_h, next_c, &mut []),
            }
        }
    }
}

/// The backward of [`ForwardStep`] over every row.
struct BackwardStep<'a, C> {
    hidden: usize,
    len: usize,
    t: usize,
    /// This step's tape, `[B, SAVED H]`.
    saved: &'a [f32],
    h: &'a [f32],
    dh: &'a [f32],
    dc: &'a [f32],
    /// Every step's x-side gradient, `[B L, GATES H]`.
    dgx: &'a mut [f32],
    /// This step's hidden-side gradient, `[B, GATES H]`.
    dgh: &'a mut [f32],
    carried_h: &'a mut [f32],
    carried_c: &'a mut [f32],
    cell: PhantomData<C>,
}

impl<C: Cell> WithSimd for BackwardStep<'_, C> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let n = self.hidden;
        let (width, cw) = (C::GATES * n, if C::CELL_STATE { n } else { 0 });
        for b in 0..self.h.len() / n {
            C::backward::<S>(
                &self.saved[b * C::SAVED * n..][..C::SAVED * n],
                &self.h[b * n..][..n],
                &self.dh[b * n..][..n],
                &self.dc[b * cw..][..cw],
                &mut self.dgx[(b * self.len + self.t) * width..][..width],
                &mut self.dgh[b * width..][..width],
                &mut self.carried_h[b * n..][..n],
                &mut self.carried_c[b * cw..][..cw],
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::simd::vectorized_or_scalar;
    use super::*;
    use rand::{Rng, SeedableRng};

    /// A forward step of cell `C` over `rows` rows of `hidden` units, then its backward, lane by
    /// lane in scalar code or in the vector instructions the layer runs them with: every output.
    fn step<C: Cell>(scalar: bool, rows: usize, hidden: usize) -> Vec<Vec<f32>> {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(hidden as u64);
        let mut random =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-2.0..2.0)).collect() };
        let (width, cells) = (
            C::GATES * hidden,
            if C::CELL_STATE { rows * hidden } else { 0 },
        );
        let [gx, b_x, gh, b_h, h, c, dh, dc] = [
            rows * width,
            width,
            rows * width,
            width,
            rows * hidden,
            cells,
            rows * hidden,
            cells,
        ]
        .map(&mut random);
        let forward = |next_h: &mut [f32], next_c: &mut [f32], saved: Option<&mut [f32]>| {
            let kernel = ForwardStep::<C> {
                hidden,
                len: 1,
                t: 0,
                gx: &gx,
                b_x: &b_x,
                gh: &gh,
                b_h: &b_h,
                h: &h,
                c: &c,
                next_h,
                next_c,
                saved,
                cell: PhantomData,
            };
            vectorized_or_scalar(scalar, hidden, kernel);
        };
        let (mut next_h, mut next_c) = (vec![0.0; rows * hidden], vec![0.0; cells]);
        let mut saved = vec![0.0; rows * C::SAVED * hidden];
        forward(&mut next_h, &mut next_c, Some(&mut saved));
        // The untaped forward, which the target networks run.
        let (mut untaped_h, mut untaped_c) = (vec![0.0; rows * hidden], vec![0.0; cells]);
        forward(&mut untaped_h, &mut untaped_c, None);
        let (mut dgx, mut dgh) = (vec![0.0; rows * width], vec![0.0; rows * width]);
        let (mut carried_h, mut carried_c) = (vec![0.0; rows * hidden], vec![0.0; cells]);
        let kernel = BackwardStep::<C> {
            hidden,
            len: 1,
            t: 0,
            saved: &saved,
            h: &h,
            dh: &dh,
            dc: &dc,
            dgx: &mut dgx,
            dgh: &mut dgh,
            carried_h: &mut carried_h,
            carried_c: &mut carried_c,
            cell: PhantomData,
        };
        vectorized_or_scalar(scalar, hidden, kernel);
        vec![
            next_h, next_c, saved, dgx, dgh, carried_h, carried_c, untaped_h, untaped_c,
        ]
    }

    /// The lanes `vectorized_along` runs a kernel `hidden` units wide in.
    struct LaneCount;

    impl WithSimd for LaneCount {
        type Output = usize;

        fn with_simd<S: Simd>(self, _: S) -> usize {
            size_of::<S::f32s>() / size_of::<f32>()
        }
    }

    fn assert_same_bits<C: Cell>(hidden: usize) {
        let (scalar, vector) = (step::<C>(true, 3, hidden), step::<C>(false, 3, hidden));
        let cell = std::any::type_name::<C>();
        let bits = |x: &[f32]| x.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for (i, (s, v)) in scalar.iter().zip(&vector).enumerate() {
            assert_eq!(bits(s), bits(v), "{cell}, {hidden} units, output {i}");
        }
        let [taped_h, taped_c, untaped_h, untaped_c] = [0, 1, 7, 8].map(|i| bits(&scalar[i]));
        assert_eq!(
            (taped_h, taped_c),
            (untaped_h, untaped_c),
            "{cell}: untaped"
        );
        // The GRU has no `c`, and the LSTM carries its gradient through `c` alone.
        let written = |i: usize| scalar[i].iter().any(|x| *x != 0.0);
        let outputs: &[usize] = if C::CELL_STATE {
            &[0, 1, 2, 3, 4, 6]
        } else {
            &[0, 2, 3, 4, 5]
        };
        for &i in outputs {
            assert!(
                written(i),
                "{cell}, {hidden} units: output {i} is all zeros"
            );
        }
    }

    #[test]
    fn the_cpus_instruction_sets_give_the_scalar_codes_bits() {
        // 16 and 32 units run sixteen lanes wide under AVX-512 where the CPU has it; 8 runs
        // eight wide under AVX2, and 12 leaves four units to the scalar tail.
        #[cfg(target_arch = "x86_64")]
        for hidden in [8, 12, 16, 32] {
            let expected = if pulp::x86::V4::try_new().is_some() && hidden % 16 == 0 {
                16
            } else if pulp::x86::V3::try_new().is_some() {
                8
            } else {
                continue;
            };
            let lanes = vectorized_or_scalar(false, hidden, LaneCount);
            assert_eq!(lanes, expected, "{hidden} units");
        }
        for hidden in [8, 12, 16, 32] {
            assert_same_bits::<GruCell>(hidden);
            assert_same_bits::<LstmCell>(hidden);
        }
    }
}
