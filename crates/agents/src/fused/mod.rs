//! Fused layers for the flex CPU backend: the GRU, the LSTM, wide attention and the dense layers
//! (`dense.rs`); and Adam's step in one pass (`adam.rs`).
//!
//! Burn's recurrent layers run one gate controller per gate (two matmuls each per step),
//! compute their transcendentals with scalar libm calls, and write every step into an output
//! tensor whose gradient is as large as the whole sequence, once per step, so their backward
//! grows with L^2; its attention is five passes over tracked `[B, C, L, L]` tensors and a
//! thousand tiny batched matmuls. The encoders need only the last state and one small head
//! dimension, so here each layer is one operation with its own backward (a Burn backend
//! extension): see `recurrent.rs` and `attention.rs`. Large operations split the batch into
//! pieces of rows run on every core, and the elementwise arithmetic vectorises (`simd.rs`).
//!
//! The layers keep Burn's parameters (and so its initialisation and checkpoints); only the
//! arithmetic is new. They run on the flex backend, plain or under autodiff; other backends
//! (wgpu) run Burn's layers, and the tests hold the two to 1e-5, outputs and gradients.

mod adam;
mod attention;
mod dense;
mod recurrent;
mod simd;

pub use adam::Adam;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, DispatchDevice, Flex, backend_extension};
use burn::nn::{GateController, Gru, Linear, Lstm};
use burn::prelude::*;

use attention::{AttentionTape, attention_backward, attention_forward};
use dense::{DenseTape, dense_backward, dense_forward};
use recurrent::{Cell, GruCell, LstmCell, Tape};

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

    /// The last hidden state of an LSTM over `x` from `h_0 = c_0 = 0`.
    ///
    /// # Shapes
    /// `x` `[B, L, D]`; `w_x` `[D, 4H]` and `w_h` `[H, 4H]` with the gates in the order input,
    /// forget, output, cell; `b_x`, `b_h` `[4H]` -> `[B, H]`
    fn lstm_last(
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

    /// A dense layer, `x w + b`, rectified (`max(0, .)`) when `relu`.
    ///
    /// # Shapes
    /// `x` `[B, K]`, `w` `[K, N]`, `b` `[N]` -> `[B, N]`
    fn dense(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
        relu: bool,
    ) -> FloatTensor<Self>;
}

/// `layer` on `x`, rectified when `relu`: one fused operation on the flex backend, Burn's
/// `Linear` and `relu` elsewhere.
///
/// # Shapes
/// `[B, K] -> [B, N]`
pub fn dense(layer: &Linear, x: Tensor<2>, relu: bool) -> Tensor<2> {
    if !runs_fused(&x) {
        return unfused_dense(layer, x, relu);
    }
    Tensor::from_dispatch(<Dispatch as FusedOps>::dense(
        x.into_dispatch(),
        layer.weight.val().into_dispatch(),
        bias(layer).into_dispatch(),
        relu,
    ))
}

/// [`dense`] in Burn's layers: the reference for the fused one, and the path of other
/// backends.
pub fn unfused_dense(layer: &Linear, x: Tensor<2>, relu: bool) -> Tensor<2> {
    let out = layer.forward(x);
    if relu {
        burn::tensor::activation::relu(out)
    } else {
        out
    }
}

/// The output of `gru` at the last step of `window`: fused on the flex backend, Burn's layer
/// elsewhere (and for settings the fused cell does not cover: clipping, reset before the
/// matmul).
///
/// # Shapes
/// `[B, L, D] -> [B, H]`
pub fn gru_last(gru: &Gru, window: Tensor<3>) -> Tensor<2> {
    if !runs_fused(&window) || gru.clip.is_some() || !gru.reset_after {
        return unfused_gru_last(gru, window);
    }
    let (w_x, b_x, w_h, b_h) = stacked(&[&gru.reset_gate, &gru.update_gate, &gru.new_gate]);
    Tensor::from_dispatch(<Dispatch as FusedOps>::gru_last(
        window.into_dispatch(),
        w_x.into_dispatch(),
        b_x.into_dispatch(),
        w_h.into_dispatch(),
        b_h.into_dispatch(),
    ))
}

/// Burn's own GRU, its output at the last step: the reference the fused layer is tested
/// against, and the path of backends without a fused one.
pub fn unfused_gru_last(gru: &Gru, window: Tensor<3>) -> Tensor<2> {
    let len = window.dims()[1];
    last_step(gru.forward(window, None), len)
}

/// The output of `lstm` at the last step of `window`: fused on the flex backend, Burn's layer
/// elsewhere (and for settings the fused cell does not cover: coupled input and forget gates,
/// clipping, reversed or sequence-first input).
///
/// # Shapes
/// `[B, L, D] -> [B, H]`
pub fn lstm_last(lstm: &Lstm, window: Tensor<3>) -> Tensor<2> {
    let plain = lstm.clip.is_none() && !lstm.reverse && lstm.batch_first;
    let Some(forget) = lstm
        .forget_gate
        .as_ref()
        .filter(|_| plain && runs_fused(&window))
    else {
        return unfused_lstm_last(lstm, window);
    };
    let gates = [&lstm.input_gate, forget, &lstm.output_gate, &lstm.cell_gate];
    let (w_x, b_x, w_h, b_h) = stacked(&gates);
    Tensor::from_dispatch(<Dispatch as FusedOps>::lstm_last(
        window.into_dispatch(),
        w_x.into_dispatch(),
        b_x.into_dispatch(),
        w_h.into_dispatch(),
        b_h.into_dispatch(),
    ))
}

/// Burn's own LSTM, its output at the last step: the reference the fused layer is tested
/// against, and the path of backends without a fused one.
pub fn unfused_lstm_last(lstm: &Lstm, window: Tensor<3>) -> Tensor<2> {
    let len = window.dims()[1];
    last_step(lstm.forward(window, None).0, len)
}

/// The newest step of a recurrent layer's outputs. `narrow` keeps one slice of the sequence,
/// so its gradient is a single scatter, not one zero tensor per step.
fn last_step(outputs: Tensor<3>, len: usize) -> Tensor<2> {
    let [batch, _, hidden] = outputs.dims();
    outputs.narrow(1, len - 1, 1).reshape([batch, hidden])
}

/// The gates' input and hidden weights and biases side by side, in the order given:
/// `[D, G H]`, `[G H]`, `[H, G H]`, `[G H]`.
fn stacked(gates: &[&GateController]) -> (Tensor<2>, Tensor<1>, Tensor<2>, Tensor<1>) {
    let stack = |linear: fn(&GateController) -> &Linear| {
        let weights = gates.iter().map(|g| linear(g).weight.val()).collect();
        let biases = gates.iter().map(|g| bias(linear(g))).collect();
        (Tensor::cat(weights, 1), Tensor::cat(biases, 0))
    };
    let (w_x, b_x) = stack(|g| &g.input_transform);
    let (w_h, b_h) = stack(|g| &g.hidden_transform);
    (w_x, b_x, w_h, b_h)
}

/// [`FusedOps::wide_attention`]: fused on the flex backend, Burn's operations elsewhere.
///
/// # Shapes
/// `[B, L, 3 C H] -> [B, L, C H]`
///
/// # Panics
/// Where `qkv`'s width is not `3 C H` for some `H > 0` (an encoder built wrong).
pub fn wide_attention(qkv: Tensor<3>, heads: usize) -> Tensor<3> {
    let width = qkv.dims()[2];
    assert!(
        heads > 0 && width > 0 && width.is_multiple_of(3 * heads),
        "attention's queries, keys and values are {width} wide, not 3 x {heads} heads"
    );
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
fn runs_fused<const D: usize>(tensor: &Tensor<D>) -> bool {
    is_flex(&tensor.device())
}

/// Whether `device` (or its autodiff twin) is the flex CPU backend's, which the fused layers
/// run on.
pub(crate) fn is_flex(device: &Device) -> bool {
    matches!(
        device.clone().inner().as_dispatch(),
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
        recurrent::forward::<GruCell>(&x, &w_x, &b_x, &w_h, &b_h, false).0
    }

    fn lstm_last(
        x: FlexTensor,
        w_x: FlexTensor,
        b_x: FlexTensor,
        w_h: FlexTensor,
        b_h: FlexTensor,
    ) -> FlexTensor {
        recurrent::forward::<LstmCell>(&x, &w_x, &b_x, &w_h, &b_h, false).0
    }

    fn wide_attention(qkv: FlexTensor, heads: usize) -> FlexTensor {
        attention_forward(&qkv, heads, false).0
    }

    fn dense(x: FlexTensor, w: FlexTensor, b: FlexTensor, relu: bool) -> FlexTensor {
        dense_forward(&x, &w, &b, relu)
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
        tracked_recurrent::<GruCell, C>([x, w_x, b_x, w_h, b_h])
    }

    fn lstm_last(
        x: FloatTensor<Self>,
        w_x: FloatTensor<Self>,
        b_x: FloatTensor<Self>,
        w_h: FloatTensor<Self>,
        b_h: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        tracked_recurrent::<LstmCell, C>([x, w_x, b_x, w_h, b_h])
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

    fn dense(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
        relu: bool,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct DenseBackward;

        impl Backward<Flex, 3> for DenseBackward {
            type State = DenseTape;

            fn backward(self, ops: Ops<DenseTape, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
                let grad = grads.consume::<Flex>(&ops.node);
                let wants = ops.parents.each_ref().map(Option::is_some);
                let computed = dense_backward(&ops.state, &grad, wants);
                for (parent, grad) in ops.parents.into_iter().zip(computed) {
                    if let (Some(node), Some(grad)) = (parent, grad) {
                        grads.register::<Flex>(node.id, grad);
                    }
                }
            }
        }

        let nodes = [&x, &w, &b].map(|t| t.node());
        let [x, w, b] = [x, w, b].map(|t| t.into_primitive());
        match DenseBackward.prepare::<C>(nodes).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let out = dense_forward(&x, &w, &b, relu);
                prep.finish(DenseTape::new(x, w, &out, relu), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(dense_forward(&x, &w, &b, relu)),
        }
    }
}

/// A fused recurrent layer under autodiff: the tapes of the forward pass when anything is
/// tracked, and [`recurrent::backward`] as its backward step.
fn tracked_recurrent<R: Cell, C: CheckpointStrategy>(
    inputs: [FloatTensor<Autodiff<Flex, C>>; 5],
) -> FloatTensor<Autodiff<Flex, C>> {
    #[derive(Debug)]
    struct RecurrentBackward<R>(std::marker::PhantomData<R>);

    impl<R: Cell> Backward<Flex, 5> for RecurrentBackward<R> {
        type State = Vec<Tape<R>>;

        fn backward(self, ops: Ops<Vec<Tape<R>>, 5>, grads: &mut Gradients, _: &mut Checkpointer) {
            let grad = grads.consume::<Flex>(&ops.node);
            let wants_x = ops.parents[0].is_some();
            let computed = recurrent::backward(&ops.state, &grad, wants_x);
            for (parent, grad) in ops.parents.into_iter().zip(computed) {
                if let (Some(node), Some(grad)) = (parent, grad) {
                    grads.register::<Flex>(node.id, grad);
                }
            }
        }
    }

    let nodes = inputs.each_ref().map(|t| t.node());
    let [x, w_x, b_x, w_h, b_h] = inputs.map(|t| t.into_primitive());
    let backward = RecurrentBackward::<R>(std::marker::PhantomData);
    match backward.prepare::<C>(nodes).compute_bound().stateful() {
        OpsKind::Tracked(prep) => {
            let (last, tapes) = recurrent::forward::<R>(&x, &w_x, &b_x, &w_h, &b_h, true);
            prep.finish(tapes, last)
        }
        OpsKind::UnTracked(prep) => {
            prep.finish(recurrent::forward::<R>(&x, &w_x, &b_x, &w_h, &b_h, false).0)
        }
    }
}

/// Rows of the batch per independent piece of a fused layer's work. The rows of a recurrent
/// layer never meet, so pieces run on as many threads as there are cores; the piece size is
/// fixed, and pieces' weight gradients are summed in order, so that results do not depend on
/// the number of cores.
const PIECE_ROWS: usize = 64;

/// Work (in multiply-adds, roughly) below which a fused operation stays on the calling
/// thread: starting a thread costs tens of microseconds, as much as a small layer's step.
const PARALLEL_WORK: usize = 1 << 21;

/// `work(start, rows)` for each piece of `batch` rows, in order: spread over
/// [`crate::threads`] (the calling one included) when the whole is at least [`PARALLEL_WORK`]
/// multiply-adds.
fn in_pieces<T: Send>(
    batch: usize,
    size: usize,
    work: impl Fn(usize, usize) -> T + Sync,
) -> Vec<T> {
    let pieces: Vec<(usize, usize)> = (0..batch)
        .step_by(PIECE_ROWS)
        .map(|start| (start, PIECE_ROWS.min(batch - start)))
        .collect();
    let threads = if size >= PARALLEL_WORK {
        crate::threads().min(pieces.len())
    } else {
        1
    };
    let (pieces, work) = (&pieces, &work);
    let share = move |thread: usize| {
        let mine = pieces.iter().enumerate().skip(thread).step_by(threads);
        mine.map(|(i, &(start, rows))| (i, work(start, rows)))
            .collect::<Vec<_>>()
    };
    let mut done: Vec<(usize, T)> = std::thread::scope(|scope| {
        let others: Vec<_> = (1..threads)
            .map(|t| scope.spawn(move || share(t)))
            .collect();
        let mut done = share(0);
        for handle in others {
            done.extend(
                handle
                    .join()
                    .unwrap_or_else(|e| std::panic::resume_unwind(e)),
            );
        }
        done
    });
    done.sort_by_key(|(i, _)| *i);
    done.into_iter().map(|(_, t)| t).collect()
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
pub(crate) mod tests {
    use super::*;
    use burn::module::{ModuleVisitor, Param};
    use burn::nn::GruConfig;
    use burn::nn::LstmConfig;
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

    /// `forward(x)`, and for the loss `sum(forward(x) * readout)` every parameter's gradient
    /// of `layer` in visiting order and the gradient of `x`.
    fn outputs_and_gradients<M: Module, const D: usize>(
        layer: &M,
        x: &Tensor<D>,
        readout: &Tensor<2>,
        forward: impl FnOnce(Tensor<D>) -> Tensor<2>,
    ) -> (Vec<f32>, Vec<Vec<f32>>, Vec<f32>) {
        let out = forward(x.clone());
        let grads = (out.clone() * readout.clone()).sum().backward();
        let mut params = Grads(&grads, Vec::new());
        layer.visit(&mut params);
        let dx = x.grad(&grads).expect("the input is tracked");
        (values_of(out), params.1, values_of(dx))
    }

    #[test]
    fn pieces_come_back_in_order_whether_run_serially_or_in_parallel() {
        let expected: Vec<(usize, usize)> =
            (0..15).map(|i| (i * 64, 64)).chain([(960, 40)]).collect();
        assert_eq!(in_pieces(1000, 0, |start, rows| (start, rows)), expected);
        assert_eq!(
            in_pieces(1000, PARALLEL_WORK, |start, rows| (start, rows)),
            expected
        );
        assert_eq!(
            in_pieces(10, PARALLEL_WORK, |start, rows| (start, rows)),
            [(0, 10)]
        );
    }

    /// The fused layer against Burn's on random windows of each size: output, every
    /// parameter's gradient and the window's gradient, within 1e-5.
    pub(crate) fn assert_matches_burn<M: Module>(
        layer: &M,
        fused: fn(&M, Tensor<3>) -> Tensor<2>,
        plain: fn(&M, Tensor<3>) -> Tensor<2>,
        [batch, len, dim, hidden]: [usize; 4],
        parameters: usize,
    ) {
        let device = layer.devices()[0].clone();
        let normal = Distribution::Normal(0.0, 1.0);
        let window = Tensor::<3>::random([batch, len, dim], normal, &device).require_grad();
        // A random linear read-out, so every output carries its own gradient, averaged over
        // the batch as the losses are (a sum's gradients would carry the batch's rounding).
        let readout = Tensor::<2>::random([batch, hidden], normal, &device) / batch as f64;
        let runs: Vec<_> = [fused, plain]
            .into_iter()
            .map(|last| outputs_and_gradients(layer, &window, &readout, |w| last(layer, w)))
            .collect();
        let (fused, plain) = (&runs[0], &runs[1]);
        let case = format!("B={batch} L={len} D={dim} H={hidden}");
        assert_close(&format!("{case} output"), &fused.0, &plain.0);
        assert_eq!(fused.1.len(), parameters, "{case}: parameters");
        for (i, (f, p)) in fused.1.iter().zip(&plain.1).enumerate() {
            assert_close(&format!("{case} parameter {i}"), f, p);
        }
        assert_close(&format!("{case} window"), &fused.2, &plain.2);
    }

    /// Sizes to test; the last splits into three pieces of rows, the last one short.
    const SIZES: [[usize; 4]; 4] = [[4, 1, 3, 5], [6, 7, 3, 8], [3, 16, 5, 16], [150, 4, 3, 9]];

    #[test]
    fn the_fused_gru_matches_burns_output_and_gradients() {
        let device = Device::flex().autodiff();
        let _draws = crate::seeded(&device, 11);
        for [batch, len, dim, hidden] in SIZES {
            let gru = GruConfig::new(dim, hidden, true).init(&device);
            let size = [batch, len, dim, hidden];
            assert_matches_burn(&gru, gru_last, unfused_gru_last, size, 12);
        }
    }

    #[test]
    fn the_fused_lstm_matches_burns_output_and_gradients() {
        let device = Device::flex().autodiff();
        let _draws = crate::seeded(&device, 17);
        for [batch, len, dim, hidden] in SIZES {
            let lstm = LstmConfig::new(dim, hidden, true).init(&device);
            let size = [batch, len, dim, hidden];
            assert_matches_burn(&lstm, lstm_last, unfused_lstm_last, size, 16);
        }
    }

    #[test]
    fn fused_attention_matches_burns_output_and_gradient() {
        let device = Device::flex().autodiff();
        let _draws = crate::seeded(&device, 13);
        // (70, 4, 3, 2) splits into two pieces of rows; (2, 41, 2, 19) has a window and heads
        // that no vector width divides, so every product ends in a remainder.
        let cases = [
            (3, 1, 1, 3),
            (5, 7, 2, 3),
            (2, 16, 4, 5),
            (70, 4, 3, 2),
            (2, 41, 2, 19),
        ];
        for (batch, len, heads, dim) in cases {
            let normal = Distribution::Normal(0.0, 1.5);
            let qkv =
                Tensor::<3>::random([batch, len, 3 * heads * dim], normal, &device).require_grad();
            let readout =
                Tensor::<3>::random([batch, len, heads * dim], normal, &device) / batch as f64;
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
    fn the_fused_dense_layer_matches_burns_output_and_gradients() {
        let device = Device::flex().autodiff();
        let _draws = crate::seeded(&device, 19);
        let normal = Distribution::Normal(0.0, 1.0);
        for (batch, input, output) in [(5, 3, 4), (256, 49, 256), (7, 256, 1)] {
            for relu in [true, false] {
                let layer = burn::nn::LinearConfig::new(input, output).init(&device);
                let x = Tensor::<2>::random([batch, input], normal, &device).require_grad();
                let readout = Tensor::<2>::random([batch, output], normal, &device) / batch as f64;
                let runs: Vec<_> = [dense, unfused_dense]
                    .into_iter()
                    .map(|layer_on| {
                        outputs_and_gradients(&layer, &x, &readout, |x| layer_on(&layer, x, relu))
                    })
                    .collect();
                let case = format!("B={batch} {input}->{output} relu={relu}");
                let (fused, plain) = (&runs[0], &runs[1]);
                assert!(
                    !relu || plain.0.contains(&0.0),
                    "{case}: some outputs are rectified"
                );
                assert_close(&format!("{case} output"), &fused.0, &plain.0);
                for (i, (f, p)) in fused.1.iter().zip(&plain.1).enumerate() {
                    assert_close(&format!("{case} parameter {i}"), f, p);
                }
                assert_close(&format!("{case} input"), &fused.2, &plain.2);
                let (layer, x) = (layer.valid(), x.clone().inner());
                assert_close(
                    &format!("{case} output without autodiff"),
                    &values_of(dense(&layer, x.clone(), relu)),
                    &values_of(unfused_dense(&layer, x, relu)),
                );
            }
        }
    }

    #[test]
    fn a_frozen_dense_layer_passes_the_gradient_to_its_input_alone() {
        // As the actor's loss uses the critics: weights not tracked, the action tracked.
        let device = Device::flex().autodiff();
        let _draws = crate::seeded(&device, 23);
        let layer = burn::nn::LinearConfig::new(6, 5).init(&device).no_grad();
        let x = Tensor::<2>::random([4, 6], Distribution::Normal(0.0, 1.0), &device).require_grad();
        let [fused, plain] = [dense, unfused_dense].map(|layer_on| {
            let grads = layer_on(&layer, x.clone(), true).sum().backward();
            assert!(layer.weight.val().grad(&grads).is_none(), "frozen weights");
            values_of(x.grad(&grads).expect("x is tracked"))
        });
        assert_close("input", &fused, &plain);
    }

    /// No value is subnormal (the CPU computes with those a hundred times slower); some are
    /// zero, so the case did have gradients that vanished.
    fn assert_vanished_are_zero(what: &str, values: &[f32]) {
        let subnormal = values.iter().filter(|v| v.is_subnormal()).count();
        assert_eq!(subnormal, 0, "{what}: subnormal values");
        assert!(values.contains(&0.0), "{what}: nothing vanished");
    }

    #[test]
    fn gradients_that_vanish_over_long_windows_are_zero_and_match_burns() {
        // Through 300 steps of a small recurrent layer, the gradient of the window's first
        // frames shrinks past f32's normal range (with these weights: some draws hold an LSTM's
        // forget gate near one, and it remembers all 300); attention's weights do where one
        // score leads by far.
        let device = Device::flex().autodiff();
        let _draws = crate::seeded(&device, 29);
        let normal = Distribution::Normal(0.0, 1.0);
        let [batch, len, dim, hidden] = [2, 300, 3, 4];
        let window = Tensor::<3>::random([batch, len, dim], normal, &device).require_grad();
        let readout = Tensor::<2>::random([batch, hidden], normal, &device);
        let gru = GruConfig::new(dim, hidden, true).init(&device);
        let lstm = LstmConfig::new(dim, hidden, true).init(&device);
        let recurrent = [
            (
                "GRU",
                outputs_and_gradients(&gru, &window, &readout, |w| gru_last(&gru, w)),
            ),
            (
                "LSTM",
                outputs_and_gradients(&lstm, &window, &readout, |w| lstm_last(&lstm, w)),
            ),
        ];
        for (what, (_, _, d_window)) in &recurrent {
            assert_vanished_are_zero(&format!("{what} window gradient"), d_window);
        }
        let size = [batch, len, dim, hidden];
        assert_matches_burn(&gru, gru_last, unfused_gru_last, size, 12);
        assert_matches_burn(&lstm, lstm_last, unfused_lstm_last, size, 16);

        // Every query leans to the first key so far that the others' weights vanish.
        let (len, heads, dim) = (64, 2, 3);
        let width = 3 * heads * dim;
        let qkv: Vec<f32> = (0..batch * len * width)
            .map(|i| match (i / width % len, i % width / (heads * dim)) {
                (_, 0) => 1.0,
                (0, 1) => 60.0,
                (s, _) => ((s * 7 + i) % 11) as f32 * 0.1 - 0.5,
            })
            .collect();
        let qkv = TensorData::new(qkv, [batch, len, width]);
        let qkv = Tensor::<3>::from_data(qkv, &device).require_grad();
        let readout = Tensor::<3>::random([batch, len, heads * dim], normal, &device);
        let [fused, plain] = [wide_attention, unfused_wide_attention].map(|attend| {
            let grads = (attend(qkv.clone(), heads) * readout.clone())
                .sum()
                .backward();
            values_of(qkv.grad(&grads).expect("qkv is tracked"))
        });
        assert_vanished_are_zero("attention's gradient", &fused);
        assert_close("attention's gradient", &fused, &plain);
    }

    #[test]
    fn the_fused_gru_runs_without_autodiff_too() {
        let device = Device::flex();
        let _draws = crate::seeded(&device, 5);
        let gru = GruConfig::new(3, 6, true).init(&device);
        let window = Tensor::<3>::random([2, 9, 3], Distribution::Normal(0.0, 1.0), &device);
        assert_close(
            "untracked output",
            &values_of(gru_last(&gru, window.clone())),
            &values_of(unfused_gru_last(&gru, window)),
        );
    }
}
