//! Fused recurrent layers for the flex CPU backend.
//!
//! Burn's `Gru` runs three gate controllers per step (six matmuls), computes its transcendentals
//! with scalar libm calls, and writes every step into an output tensor whose gradient is as large
//! as the whole sequence, once per step, so its backward grows with L^2. The encoders need only
//! the last state. Here the whole sequence is one operation with its own backward
//! (backpropagation through time): the input projection of every step in one matmul, one
//! `h W_h` matmul per step, the gate arithmetic in one SIMD pass per step, and the weight
//! gradients of all steps in one matmul each. The layers keep Burn's parameters (and so its
//! initialisation and checkpoints); only the arithmetic is new. It runs on the flex backend,
//! plain or under autodiff; other backends (wgpu) run Burn's layers, and the tests hold the two
//! to 1e-5, forward and gradients.

use pulp::{Simd, WithSimd};

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::ops::FloatTensorOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, DispatchDevice, Flex, backend_extension};
use burn::nn::{Gru, Linear};
use burn::prelude::*;

/// Operations the flex backend runs fused; see the module's documentation.
#[backend_extension(Flex, Autodiff)]
pub trait FusedOps: Backend {
    /// The last hidden state of a GRU (reset gate applied after the hidden matmul, as Burn's
    /// default and cuDNN) over `x` from `h_0 = 0`.
    ///
    /// # Shapes
    /// `x` `[B, L, D]`; `w_x` `[D, 3H]` and `w_h` `[H, 3H]` with the gates in the order reset,
    /// update, new; `b_x`, `b_h` `[3H]` -> `[B, H]`
    fn gru_last(
        x: FloatTensor<Self>,
        w_x: FloatTensor<Self>,
        b_x: FloatTensor<Self>,
        w_h: FloatTensor<Self>,
        b_h: FloatTensor<Self>,
    ) -> FloatTensor<Self>;

    /// Scaled dot-product attention of `heads` heads, each `dim` wide, over the window:
    /// `softmax(q k^T / sqrt(dim)) v` per head, the heads' outputs side by side.
    ///
    /// # Shapes
    /// `qkv` `[B, L, 3 C H]` (the queries of every head, then the keys, then the values) ->
    /// `[B, L, C H]`
    fn wide_attention(qkv: FloatTensor<Self>, heads: usize) -> FloatTensor<Self>;
}

/// The output of `gru` at the last step of `window`: fused on the flex backend, Burn's layer
/// elsewhere.
///
/// # Shapes
/// `[B, L, D] -> [B, H]`
pub fn gru_last(gru: &Gru, window: Tensor<3>) -> Tensor<2> {
    if !runs_fused(&window) {
        return unfused_gru_last(gru, window);
    }
    let gates = [&gru.reset_gate, &gru.update_gate, &gru.new_gate];
    let stack = |linear: fn(&burn::nn::GateController) -> &Linear| {
        let weights = gates.iter().map(|g| linear(g).weight.val()).collect();
        let biases = gates.iter().map(|g| bias(linear(g))).collect();
        (Tensor::cat(weights, 1), Tensor::cat(biases, 0))
    };
    let (w_x, b_x) = stack(|g| &g.input_transform);
    let (w_h, b_h) = stack(|g| &g.hidden_transform);
    Tensor::from_dispatch(<Dispatch as FusedOps>::gru_last(
        window.into_dispatch(),
        w_x.into_dispatch(),
        b_x.into_dispatch(),
        w_h.into_dispatch(),
        b_h.into_dispatch(),
    ))
}

/// Burn's own GRU, its output at the last step: the reference the fused layer is tested
/// against, and the path of backends without a fused one. `narrow` keeps one slice of the
/// sequence, so its gradient is a single scatter.
pub fn unfused_gru_last(gru: &Gru, window: Tensor<3>) -> Tensor<2> {
    let [batch, len, _] = window.dims();
    let outputs = gru.forward(window, None);
    let hidden = outputs.dims()[2];
    outputs.narrow(1, len - 1, 1).reshape([batch, hidden])
}

/// [`FusedOps::wide_attention`]: fused on the flex backend, Burn's operations elsewhere.
///
/// # Shapes
/// `[B, L, 3 C H] -> [B, L, C H]`
pub fn wide_attention(qkv: Tensor<3>, heads: usize) -> Tensor<3> {
    if !runs_fused(&qkv) {
        return unfused_wide_attention(qkv, heads);
    }
    Tensor::from_dispatch(<Dispatch as FusedOps>::wide_attention(
        qkv.into_dispatch(),
        heads,
    ))
}

/// [`FusedOps::wide_attention`] in Burn's operations: the reference for the fused one, and
/// the path of other backends.
pub fn unfused_wide_attention(qkv: Tensor<3>, heads: usize) -> Tensor<3> {
    let [batch, len, width] = qkv.dims();
    let dim = width / (3 * heads);
    // [B, L, 3CH] -> [B, 3C, L, H]: one batched matmul per product for all heads at once.
    let qkv = qkv.reshape([batch, len, 3 * heads, dim]).swap_dims(1, 2);
    let q = qkv.clone().narrow(1, 0, heads);
    let k = qkv.clone().narrow(1, heads, heads);
    let v = qkv.narrow(1, 2 * heads, heads);
    let scores = q.matmul(k.swap_dims(2, 3)) / (dim as f64).sqrt();
    let attended = burn::tensor::activation::softmax(scores, 3).matmul(v); // [B, C, L, H]
    attended.swap_dims(1, 2).reshape([batch, len, heads * dim])
}

/// Whether `tensor` lives on the flex backend (with or without autodiff).
fn runs_fused(tensor: &Tensor<3>) -> bool {
    matches!(
        tensor.device().inner().as_dispatch(),
        DispatchDevice::Flex(_)
    )
}

/// A layer's bias, zeros when it has none.
fn bias(linear: &Linear) -> Tensor<1> {
    match &linear.bias {
        Some(b) => b.val(),
        None => Tensor::zeros([linear.weight.dims()[1]], &linear.weight.device()),
    }
}

impl FusedOps for Flex {
    fn gru_last(
        x: FlexTensor,
        w_x: FlexTensor,
        b_x: FlexTensor,
        w_h: FlexTensor,
        b_h: FlexTensor,
    ) -> FlexTensor {
        gru_forward(&x, &w_x, &b_x, &w_h, &b_h, false).0
    }

    fn wide_attention(qkv: FlexTensor, heads: usize) -> FlexTensor {
        attention_forward(&qkv, heads, false).0
    }
}

impl<C: CheckpointStrategy> FusedOps for Autodiff<Flex, C> {
    fn gru_last(
        x: FloatTensor<Self>,
        w_x: FloatTensor<Self>,
        b_x: FloatTensor<Self>,
        w_h: FloatTensor<Self>,
        b_h: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct GruBackward;

        impl Backward<Flex, 5> for GruBackward {
            type State = Vec<GruTape>;

            fn backward(
                self,
                ops: Ops<Vec<GruTape>, 5>,
                grads: &mut Gradients,
                _: &mut Checkpointer,
            ) {
                let grad = grads.consume::<Flex>(&ops.node);
                let wants_x = ops.parents[0].is_some();
                let [dx, dw_x, db_x, dw_h, db_h] = gru_backward(&ops.state, &grad, wants_x);
                for (parent, grad) in ops.parents.into_iter().zip([dx, dw_x, db_x, dw_h, db_h]) {
                    if let (Some(node), Some(grad)) = (parent, grad) {
                        grads.register::<Flex>(node.id, grad);
                    }
                }
            }
        }

        let nodes = [x.node(), w_x.node(), b_x.node(), w_h.node(), b_h.node()];
        let [x, w_x, b_x, w_h, b_h] = [x, w_x, b_x, w_h, b_h].map(|t| t.into_primitive());
        match GruBackward.prepare::<C>(nodes).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (last, tapes) = gru_forward(&x, &w_x, &b_x, &w_h, &b_h, true);
                prep.finish(tapes, last)
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(gru_forward(&x, &w_x, &b_x, &w_h, &b_h, false).0)
            }
        }
    }

    fn wide_attention(qkv: FloatTensor<Self>, heads: usize) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct AttentionBackward;

        impl Backward<Flex, 1> for AttentionBackward {
            type State = Vec<AttentionTape>;

            fn backward(
                self,
                ops: Ops<Vec<AttentionTape>, 1>,
                grads: &mut Gradients,
                _: &mut Checkpointer,
            ) {
                let grad = grads.consume::<Flex>(&ops.node);
                if let [Some(node)] = ops.parents {
                    grads.register::<Flex>(node.id, attention_backward(&ops.state, &grad));
                }
            }
        }

        let node = qkv.node();
        let qkv = qkv.into_primitive();
        match AttentionBackward
            .prepare::<C>([node])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let (out, tapes) = attention_forward(&qkv, heads, true);
                prep.finish(tapes, out)
            }
            OpsKind::UnTracked(prep) => prep.finish(attention_forward(&qkv, heads, false).0),
        }
    }
}

/// Rows of the batch per independent piece of a fused layer's work. The rows of a recurrent
/// layer never meet, so pieces run on as many threads as there are cores; the piece size is
/// fixed, and pieces' weight gradients are summed in order, so that results do not depend on
/// the number of cores.
const PIECE_ROWS: usize = 64;

/// Threads the fused layers spread their pieces over: `POLAB_THREADS` when set (a worker
/// running several jobs at once may want 1), else one per core.
pub fn threads() -> usize {
    std::env::var("POLAB_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .filter(|&n: &usize| n > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// `work(start, rows)` for each piece of `batch` rows, in order, spread over [`threads`].
fn in_pieces<T: Send>(batch: usize, work: impl Fn(usize, usize) -> T + Sync) -> Vec<T> {
    let pieces: Vec<(usize, usize)> = (0..batch)
        .step_by(PIECE_ROWS)
        .map(|start| (start, PIECE_ROWS.min(batch - start)))
        .collect();
    let threads = threads().min(pieces.len());
    if threads <= 1 {
        return pieces
            .iter()
            .map(|&(start, rows)| work(start, rows))
            .collect();
    }
    let (pieces, work) = (&pieces, &work);
    let mut done: Vec<(usize, T)> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|thread| {
                scope.spawn(move || {
                    let mine = pieces.iter().enumerate().skip(thread).step_by(threads);
                    mine.map(|(i, &(start, rows))| (i, work(start, rows)))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .collect()
    });
    done.sort_by_key(|(i, _)| *i);
    done.into_iter().map(|(_, t)| t).collect()
}

/// The last state of a GRU over every row of `x`, and the tapes of its pieces when `keep`.
fn gru_forward(
    x: &FlexTensor,
    w_x: &FlexTensor,
    b_x: &FlexTensor,
    w_h: &FlexTensor,
    b_h: &FlexTensor,
    keep: bool,
) -> (FlexTensor, Vec<GruTape>) {
    let batch = dims3(x)[0];
    let pieces = in_pieces(batch, |start, rows| {
        let x = x.narrow(0, start, rows);
        GruTape::run(x, w_x.clone(), b_x, w_h.clone(), b_h, keep)
    });
    let (lasts, tapes): (Vec<_>, Vec<_>) = pieces.into_iter().unzip();
    (
        Flex::float_cat(lasts, 0),
        tapes.into_iter().flatten().collect(),
    )
}

/// The gradients of x, W_x, b_x, W_h and b_h from the tapes of [`gru_forward`] and the
/// gradient of its output.
fn gru_backward(tapes: &[GruTape], grad: &FlexTensor, wants_x: bool) -> [Option<FlexTensor>; 5] {
    let batch = grad.layout().shape()[0];
    let pieces = in_pieces(batch, |start, rows| {
        tapes[start / PIECE_ROWS]
            .clone()
            .backward(grad.narrow(0, start, rows), wants_x)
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

/// What the backward pass of a fused GRU needs from its forward pass, for one piece of rows.
#[derive(Debug, Clone)]
struct GruTape {
    /// `[B L, D]`, rows in (batch, step) order.
    x: FlexTensor,
    w_x: FlexTensor,
    w_h: FlexTensor,
    batch: usize,
    len: usize,
    hidden: usize,
    /// The state entering each step, `[L B, H]` (`h_0 = 0` first).
    states: FlexTensor,
    /// Per step and row: the reset, update and new gates and the new gate's hidden part
    /// `(W_hn h + b_hn)`, `[L B, 4 H]`.
    gates: FlexTensor,
}

impl GruTape {
    /// The last state, and the tape when `keep`.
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
        let x = Flex::float_reshape(x, Shape::new([batch * len, dim]));
        let gx = Flex::float_matmul(x.clone(), w_x.clone());
        let (gx, b_x, b_h) = (values(&gx), values(b_x), values(b_h));
        let mut states = Vec::with_capacity(if keep { len * batch * hidden } else { 0 });
        let mut gates = vec![0.0; if keep { len * batch * hidden * 4 } else { 0 }];
        let mut state = tensor(vec![0.0; batch * hidden], [batch, hidden]);
        let arch = pulp::Arch::new();
        for t in 0..len {
            let gh = Flex::float_matmul(state.clone(), w_h.clone());
            let (gh, h) = (values(&gh), values(&state));
            if keep {
                states.extend_from_slice(&h);
            }
            let mut next = vec![0.0; batch * hidden];
            arch.dispatch(ForwardStep {
                hidden,
                len,
                t,
                gx: &gx,
                b_x: &b_x,
                gh: &gh,
                b_h: &b_h,
                h: &h,
                next: &mut next,
                saved: keep.then(|| &mut gates[t * batch * hidden * 4..][..batch * hidden * 4]),
            });
            state = tensor(next, [batch, hidden]);
        }
        let tape = keep.then(|| Self {
            x,
            w_x,
            w_h,
            batch,
            len,
            hidden,
            states: tensor(states, [len * batch, hidden]),
            gates: tensor(gates, [len * batch, 4 * hidden]),
        });
        (state, tape)
    }

    /// The gradients of x, W_x, b_x, W_h and b_h given that of the last state (x's only when
    /// `wants_x`).
    fn backward(self, grad: FlexTensor, wants_x: bool) -> [Option<FlexTensor>; 5] {
        let (batch, len, hidden) = (self.batch, self.len, self.hidden);
        let rows = batch * hidden;
        let w_h_t = Flex::float_transpose(self.w_h);
        // Pre-activation gradients: x side in (batch, step) row order like x, hidden side in
        // (step, batch) order like the states.
        let mut dgx = vec![0.0; batch * len * 3 * hidden];
        let mut dgh = vec![0.0; len * batch * 3 * hidden];
        let mut dh = values(&grad).to_vec();
        let (states, gates) = (values(&self.states), values(&self.gates));
        let arch = pulp::Arch::new();
        for t in (0..len).rev() {
            let mut carried = vec![0.0; rows];
            arch.dispatch(BackwardStep {
                hidden,
                len,
                t,
                gates: &gates[t * batch * hidden * 4..][..batch * hidden * 4],
                h: &states[t * rows..][..rows],
                dh: &dh,
                dgx: &mut dgx,
                dgh: &mut dgh[t * batch * 3 * hidden..][..batch * 3 * hidden],
                carried: &mut carried,
            });
            if t > 0 {
                let step = &dgh[t * batch * 3 * hidden..(t + 1) * batch * 3 * hidden];
                let through =
                    Flex::float_matmul(tensor(step.to_vec(), [batch, 3 * hidden]), w_h_t.clone());
                for (c, g) in carried.iter_mut().zip(values(&through).iter()) {
                    *c += g;
                }
            }
            dh = carried;
        }
        let dgx = tensor(dgx, [batch * len, 3 * hidden]);
        let dgh = tensor(dgh, [len * batch, 3 * hidden]);
        let column_sums = |t: &FlexTensor| {
            Flex::float_reshape(Flex::float_sum_dim(t.clone(), 0), Shape::new([3 * hidden]))
        };
        let dx = wants_x.then(|| {
            let dim = self.w_x.layout().shape()[0];
            let dx = Flex::float_matmul(dgx.clone(), Flex::float_transpose(self.w_x.clone()));
            Flex::float_reshape(dx, Shape::new([batch, len, dim]))
        });
        let dw_x = Flex::float_matmul(Flex::float_transpose(self.x), dgx.clone());
        let dw_h = Flex::float_matmul(Flex::float_transpose(self.states), dgh.clone());
        [
            dx,
            Some(dw_x),
            Some(column_sums(&dgx)),
            Some(dw_h),
            Some(column_sums(&dgh)),
        ]
    }
}

/// The gate arithmetic of forward step `t` over every row, in the widest SIMD the CPU has
/// (the kernels below are inlined into `with_simd`, which pulp compiles per instruction set).
struct ForwardStep<'a> {
    hidden: usize,
    len: usize,
    t: usize,
    /// Every step's input projection, `[B L, 3H]`.
    gx: &'a [f32],
    b_x: &'a [f32],
    /// This step's hidden projection, `[B, 3H]`.
    gh: &'a [f32],
    b_h: &'a [f32],
    h: &'a [f32],
    next: &'a mut [f32],
    /// This step's part of the tape, `[B, 4H]`, when one is kept.
    saved: Option<&'a mut [f32]>,
}

impl WithSimd for ForwardStep<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(mut self, _: S) {
        let n = self.hidden;
        let rows = self.h.chunks_exact(n).zip(self.next.chunks_exact_mut(n));
        for (b, (h, next)) in rows.enumerate() {
            let gx = &self.gx[(b * self.len + self.t) * 3 * n..][..3 * n];
            let gh = &self.gh[b * 3 * n..][..3 * n];
            match &mut self.saved {
                Some(saved) => {
                    let saved = &mut saved[b * 4 * n..][..4 * n];
                    gru_cell::<true>(gx, self.b_x, gh, self.b_h, h, next, saved);
                }
                None => gru_cell::<false>(gx, self.b_x, gh, self.b_h, h, next, &mut []),
            }
        }
    }
}

/// The backward of [`ForwardStep`] over every row.
struct BackwardStep<'a> {
    hidden: usize,
    len: usize,
    t: usize,
    /// This step's tape, `[B, 4H]`.
    gates: &'a [f32],
    h: &'a [f32],
    dh: &'a [f32],
    /// Every step's x-side gradient, `[B L, 3H]`.
    dgx: &'a mut [f32],
    /// This step's hidden-side gradient, `[B, 3H]`.
    dgh: &'a mut [f32],
    carried: &'a mut [f32],
}

impl WithSimd for BackwardStep<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let n = self.hidden;
        let rows = self.h.chunks_exact(n).zip(self.dh.chunks_exact(n));
        let rows = rows.zip(self.carried.chunks_exact_mut(n));
        for (b, ((h, dh), carried)) in rows.enumerate() {
            let dgx = &mut self.dgx[(b * self.len + self.t) * 3 * n..][..3 * n];
            let dgh = &mut self.dgh[b * 3 * n..][..3 * n];
            let saved = &self.gates[b * 4 * n..][..4 * n];
            gru_cell_backward(saved, h, dh, dgx, dgh, carried);
        }
    }
}

/// One GRU step for one row: `h' = (1 - z) n + z h` with `r, z = sigmoid(x + h parts)` and
/// `n = tanh(x_n + r (W_hn h + b_hn))`; with `KEEP`, `saved` receives r, z, n and the hidden
/// part of n, one after the other.
#[inline(always)]
fn gru_cell<const KEEP: bool>(
    gx: &[f32],
    b_x: &[f32],
    gh: &[f32],
    b_h: &[f32],
    h: &[f32],
    next: &mut [f32],
    saved: &mut [f32],
) {
    let n = h.len();
    let inputs = [0, 1, 2].map(|k| {
        [
            part(gx, k, n),
            part(b_x, k, n),
            part(gh, k, n),
            part(b_h, k, n),
        ]
    });
    let [[xr, bxr, hr, bhr], [xz, bxz, hz, bhz], [xn, bxn, hn, bhn]] = inputs;
    let inputs = [xr, bxr, hr, bhr, xz, bxz, hz, bhz, xn, bxn, hn, bhn, h];
    let step = |[xr, bxr, hr, bhr, xz, bxz, hz, bhz, xn, bxn, hn, bhn, h]: [f32; 13]| {
        let r = sigmoid(xr + bxr + hr + bhr);
        let z = sigmoid(xz + bxz + hz + bhz);
        let hidden_n = hn + bhn;
        let c = tanh(xn + bxn + r * hidden_n);
        [(1.0 - z) * c + z * h, r, z, c, hidden_n]
    };
    if KEEP {
        let (sr, rest) = saved[..4 * n].split_at_mut(n);
        let (sz, rest) = rest.split_at_mut(n);
        let (sc, shn) = rest.split_at_mut(n);
        map_lanes(inputs, [next, sr, sz, sc, shn], step);
    } else {
        map_lanes(inputs, [next], |x| [step(x)[0]]);
    }
}

/// The backward of [`gru_cell`] for one row: from the gradient `dh` of its output, the
/// pre-activation gradients of the x side (`dgx`) and the hidden side (`dgh`), and the part of
/// the previous state's gradient that skips the matmul (`carried = dh z`).
#[inline(always)]
fn gru_cell_backward(
    saved: &[f32],
    h: &[f32],
    dh: &[f32],
    dgx: &mut [f32],
    dgh: &mut [f32],
    carried: &mut [f32],
) {
    let n = h.len();
    let inputs = [
        part(saved, 0, n),
        part(saved, 1, n),
        part(saved, 2, n),
        part(saved, 3, n),
        h,
        dh,
    ];
    let (dxr, rest) = dgx[..3 * n].split_at_mut(n);
    let (dxz, dxn) = rest.split_at_mut(n);
    let (dhr, rest) = dgh[..3 * n].split_at_mut(n);
    let (dhz, dhn) = rest.split_at_mut(n);
    let outputs = [dxr, dxz, dxn, dhr, dhz, dhn, carried];
    map_lanes(inputs, outputs, |[r, z, c, hidden_n, h, g]| {
        let dc = g * (1.0 - z) * (1.0 - c * c);
        let dr = dc * hidden_n * r * (1.0 - r);
        let dz = g * (h - c) * z * (1.0 - z);
        [dr, dz, dc, dr, dz, dc * r, g * z]
    });
}

/// `outputs[o][j] = f(inputs[..][j])[o]` for every `j`, eight lanes at a time through local
/// arrays: the compiler can then keep each lane in a vector register, which it will not do
/// across a dozen slices it cannot prove apart.
#[inline(always)]
fn map_lanes<const I: usize, const O: usize>(
    inputs: [&[f32]; I],
    mut outputs: [&mut [f32]; O],
    f: impl Fn([f32; I]) -> [f32; O],
) {
    const W: usize = 8;
    let n = outputs[0].len();
    let mut j = 0;
    while j + W <= n {
        let lanes: [&[f32; W]; I] = inputs.map(|s| s[j..j + W].try_into().expect("W wide"));
        let mut out = [[0.0f32; W]; O];
        for l in 0..W {
            let v = f(lanes.map(|s| s[l]));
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
        let v = f(inputs.map(|s| s[j]));
        for (dst, v) in outputs.iter_mut().zip(v) {
            dst[j] = v;
        }
    }
}

/// The attention of [`FusedOps::wide_attention`] over every row, and the tapes of its pieces
/// when `keep`.
fn attention_forward(
    qkv: &FlexTensor,
    heads: usize,
    keep: bool,
) -> (FlexTensor, Vec<AttentionTape>) {
    let [batch, len, width] = dims3(qkv);
    let dim = width / (3 * heads);
    let pieces = in_pieces(batch, |start, rows| {
        let qkv = qkv.narrow(0, start, rows);
        let mut out = vec![0.0; rows * len * heads * dim];
        let mut probs = vec![0.0; rows * heads * len * len];
        pulp::Arch::new().dispatch(AttentionRows {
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
fn attention_backward(tapes: &[AttentionTape], grad: &FlexTensor) -> FlexTensor {
    let batch = grad.layout().shape()[0];
    let pieces = in_pieces(batch, |start, rows| {
        let tape = &tapes[start / PIECE_ROWS];
        let [_, len, width] = dims3(&tape.qkv);
        let mut dqkv = vec![0.0; rows * len * width];
        pulp::Arch::new().dispatch(AttentionRowsBackward {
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
struct AttentionTape {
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
    let max = fold_lanes(row, row, f32::NEG_INFINITY, |m, x, _| m.max(x), f32::max);
    for x in row.iter_mut() {
        *x = exp(*x - max);
    }
    let total = fold_lanes(row, row, 0.0, |t, x, _| t + x, |a, b| a + b);
    for x in row.iter_mut() {
        *x /= total;
    }
}

/// `a . b`, eight partial sums at a time (a float sum in one accumulator cannot vectorise).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    fold_lanes(a, b, 0.0, |acc, x, y| acc + x * y, |a, b| a + b)
}

/// Folds `step` over pairs of `a` and `b` in eight independent lanes, then the lanes with
/// `merge`.
#[inline(always)]
fn fold_lanes(
    a: &[f32],
    b: &[f32],
    init: f32,
    step: impl Fn(f32, f32, f32) -> f32,
    merge: impl Fn(f32, f32) -> f32,
) -> f32 {
    let (a8, b8) = (a.chunks_exact(8), b.chunks_exact(8));
    let mut tail = init;
    for (x, y) in a8.remainder().iter().zip(b8.remainder()) {
        tail = step(tail, *x, *y);
    }
    let mut lanes = [init; 8];
    for (x, y) in a8.zip(b8) {
        for l in 0..8 {
            lanes[l] = step(lanes[l], x[l], y[l]);
        }
    }
    lanes.into_iter().fold(tail, merge)
}

/// Part `k` of a row of gates `n` wide.
#[inline(always)]
fn part(row: &[f32], k: usize, n: usize) -> &[f32] {
    &row[k * n..][..n]
}

/// `e^x` for f32 without a libm call, so that loops over it vectorise: `2^k e^r` with
/// `k = round(x / ln 2)` and Cephes' degree-6 polynomial for `e^r` (`|r| <= ln 2 / 2`);
/// within 2 ulp of `expf`, saturating at `e^-87` and `e^88`.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let x = x.clamp(-87.0, 88.0);
    let k = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - k * LN2_HI - k * LN2_LO;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let er = p * r * r + r + 1.0;
    er * f32::from_bits(((k as i32 + 127) as u32) << 23)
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

fn dims3(t: &FlexTensor) -> [usize; 3] {
    let shape = t.layout().shape();
    [shape[0], shape[1], shape[2]]
}

/// The values of a flex tensor, laid out row-major.
fn values(t: &FlexTensor) -> std::borrow::Cow<'_, [f32]> {
    match t.as_slice::<f32>() {
        Some(s) => std::borrow::Cow::Borrowed(s),
        None => std::borrow::Cow::Owned(t.to_contiguous().as_slice::<f32>().expect("f32").to_vec()),
    }
}

fn tensor<const D: usize>(values: Vec<f32>, shape: [usize; D]) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::{ModuleVisitor, Param};
    use burn::nn::GruConfig;
    use burn::tensor::Distribution;

    fn values_of<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_into_vec::<f32>().expect("f32")
    }

    fn assert_close(what: &str, fused: &[f32], plain: &[f32]) {
        assert_eq!(fused.len(), plain.len(), "{what}: lengths");
        for (i, (f, p)) in fused.iter().zip(plain).enumerate() {
            assert!(
                (f - p).abs() <= 1e-5 * p.abs().max(1.0),
                "{what}[{i}]: fused {f} vs Burn {p}"
            );
        }
    }

    /// Every parameter's gradient, in visiting order.
    struct Grads<'a>(&'a burn::tensor::Gradients, Vec<Vec<f32>>);

    impl ModuleVisitor for Grads<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let grad = param
                .val()
                .grad(self.0)
                .expect("every parameter has a gradient");
            self.1.push(values_of(grad));
        }
    }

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
        assert_eq!((tanh(-50.0), tanh(50.0)), (-1.0, 1.0));
    }

    #[test]
    fn the_fused_gru_matches_burns_output_and_gradients() {
        let device = Device::flex().autodiff();
        device.seed(11);
        // The last case splits into three pieces of rows, the last one short.
        for (batch, len, dim, hidden) in
            [(4, 1, 3, 5), (6, 7, 3, 8), (3, 16, 5, 16), (150, 4, 3, 9)]
        {
            let gru = GruConfig::new(dim, hidden, true).init(&device);
            let normal = Distribution::Normal(0.0, 1.0);
            let window = Tensor::<3>::random([batch, len, dim], normal, &device).require_grad();
            // A random linear read-out, so every output carries its own gradient.
            let readout = Tensor::<2>::random([batch, hidden], normal, &device);
            let mut runs = Vec::new();
            for last in [gru_last, unfused_gru_last] {
                let out = last(&gru, window.clone());
                let grads = (out.clone() * readout.clone()).sum().backward();
                let mut params = Grads(&grads, Vec::new());
                gru.visit(&mut params);
                let dx = window.grad(&grads).expect("the window is tracked");
                runs.push((values_of(out), params.1, values_of(dx)));
            }
            let (fused, plain) = (&runs[0], &runs[1]);
            let case = format!("B={batch} L={len} D={dim} H={hidden}");
            assert_close(&format!("{case} output"), &fused.0, &plain.0);
            assert_eq!(fused.1.len(), 12, "six weights and six biases");
            for (i, (f, p)) in fused.1.iter().zip(&plain.1).enumerate() {
                assert_close(&format!("{case} parameter {i}"), f, p);
            }
            assert_close(&format!("{case} window"), &fused.2, &plain.2);
        }
    }

    #[test]
    fn fused_attention_matches_burns_output_and_gradient() {
        let device = Device::flex().autodiff();
        device.seed(13);
        // The last case splits into two pieces of rows.
        for (batch, len, heads, dim) in [(3, 1, 1, 3), (5, 7, 2, 3), (2, 16, 4, 5), (70, 4, 3, 2)] {
            let normal = Distribution::Normal(0.0, 1.5);
            let qkv =
                Tensor::<3>::random([batch, len, 3 * heads * dim], normal, &device).require_grad();
            let readout = Tensor::<3>::random([batch, len, heads * dim], normal, &device);
            let runs: Vec<_> = [wide_attention, unfused_wide_attention]
                .into_iter()
                .map(|attend| {
                    let out = attend(qkv.clone(), heads);
                    let grads = (out.clone() * readout.clone()).sum().backward();
                    let dqkv = qkv.grad(&grads).expect("qkv is tracked");
                    (values_of(out), values_of(dqkv))
                })
                .collect();
            let case = format!("B={batch} L={len} C={heads} H={dim}");
            assert_close(&format!("{case} output"), &runs[0].0, &runs[1].0);
            assert_close(&format!("{case} gradient"), &runs[0].1, &runs[1].1);
        }
    }

    #[test]
    fn the_fused_gru_runs_without_autodiff_too() {
        let device = Device::flex();
        device.seed(5);
        let gru = GruConfig::new(3, 6, true).init(&device);
        let window = Tensor::<3>::random([2, 9, 3], Distribution::Normal(0.0, 1.0), &device);
        assert_close(
            "untracked output",
            &values_of(gru_last(&gru, window.clone())),
            &values_of(unfused_gru_last(&gru, window)),
        );
    }
}
