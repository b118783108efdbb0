//! Encoders over the observation window (thesis 5.1): the layers that turn a window of L frames
//! into features, shared in shape by the actor and the critics (never in weights).
//!
//! Every network is a [`Sequence`] part followed by a [`Dense`] stack. The sequence part is
//! what the config's `kind` selects: the flattened window (MLP), the last output of an LSTM or
//! GRU, wide multi-head self-attention, or a stack of transformer-style blocks of it (thesis
//! 8.3.1's proposal). In the critics the action joins between the two, so a
//! recurrent or attention layer sees only the observations (thesis 5.1, "Networks").

use burn::module::Param;
use burn::nn::{
    Gru, GruConfig, Identity, Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig, Lstm,
    LstmConfig,
};
use burn::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::ConfigError;

/// Which sequence layer reads the window.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EncoderKind {
    /// The window flattened into one vector, then dense layers.
    Mlp,
    /// An LSTM over the window; its last output feeds the dense layers.
    Lstm,
    /// A GRU over the window; its last output feeds the dense layers.
    Gru,
    /// Wide multi-head self-attention over the window, then dense layers.
    Attention,
}

impl std::str::FromStr for EncoderKind {
    type Err = ConfigError;

    fn from_str(s: &str) -> Result<Self, ConfigError> {
        serde_json::from_value(serde_json::Value::String(s.to_lowercase()))
            .map_err(|_| ConfigError::UnknownEncoder(s.to_owned()))
    }
}

/// How the attention encoder tells frames apart (attention itself is permutation invariant).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PositionEmbedding {
    /// Sinusoidal, as Vaswani et al. (2017).
    Fixed,
    /// A learned L x H table.
    Learned,
    /// None: the zero padding at episode starts is then the only clue to order.
    None,
}

/// The architecture of every network of an agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EncoderConfig {
    /// The sequence layer: `mlp`, `lstm`, `gru` or `attention`.
    pub kind: EncoderKind,
    /// Width of every hidden layer, recurrent ones included (thesis table A.2: 32 to 256).
    pub hidden: usize,
    /// Dense ReLU layers after the sequence layer (for `mlp`, all of its layers). The thesis's
    /// recurrent and attention networks replace the MLP's first dense layer, so an MLP of 3
    /// layers compares with a GRU or attention network of 2.
    pub layers: usize,
    /// Attention heads C, each as wide as a frame (attention only).
    pub heads: usize,
    /// Position embedding (attention only).
    pub position: PositionEmbedding,
    /// Concatenate the input window to the attention output, a residual link (attention only).
    pub residual: bool,
    /// Transformer-style blocks (attention only): 0 is the thesis's single layer; N embeds the
    /// frames `block_width` wide and stacks N blocks of wide attention and a feed-forward
    /// sublayer.
    pub blocks: usize,
    /// The width of the frames' embedding that the blocks read and write (with `blocks`).
    pub block_width: usize,
}

impl Default for EncoderConfig {
    fn default() -> Self {
        Self {
            kind: EncoderKind::Mlp,
            hidden: 256,
            layers: 2,
            heads: 2,
            position: PositionEmbedding::Fixed,
            residual: false,
            blocks: 0,
            block_width: 16,
        }
    }
}

impl EncoderConfig {
    /// Checks the values a user can get wrong, naming the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.hidden == 0 {
            return Err(ConfigError::invalid("encoder.hidden", "must be at least 1"));
        }
        if self.layers == 0 && self.kind == EncoderKind::Mlp {
            return Err(ConfigError::invalid(
                "encoder.layers",
                "must be at least 1 for an mlp",
            ));
        }
        if self.kind == EncoderKind::Attention && self.heads == 0 {
            return Err(ConfigError::invalid("encoder.heads", "must be at least 1"));
        }
        if self.blocks > 0 && self.kind != EncoderKind::Attention {
            return Err(ConfigError::invalid(
                "encoder.blocks",
                "are attention's: set kind = \"attention\" or blocks = 0",
            ));
        }
        if self.blocks > 0 && self.block_width == 0 {
            return Err(ConfigError::invalid(
                "encoder.block_width",
                "must be at least 1",
            ));
        }
        Ok(())
    }
}

/// The sequence part of a network.
///
/// # Shapes
/// `[batch, L, H] -> [batch, features]`, `features` from [`Sequence::features`].
#[derive(Module, Debug)]
#[allow(clippy::large_enum_variant)]
pub enum Sequence {
    /// The flattened window.
    Flatten(Identity),
    /// An LSTM; its output at the newest frame.
    Lstm(Lstm),
    /// A GRU; its output at the newest frame.
    Gru(Gru),
    /// Wide multi-head self-attention, flattened.
    Attention(WideAttention),
    /// Blocks of wide attention and feed-forward layers, flattened.
    Blocks(AttentionBlocks),
}

impl Sequence {
    /// The sequence part `config` describes, for windows of `len` frames of `dim` features.
    pub fn new(config: &EncoderConfig, len: usize, dim: usize, device: &Device) -> Self {
        match config.kind {
            EncoderKind::Mlp => Self::Flatten(Identity),
            EncoderKind::Lstm => Self::Lstm(LstmConfig::new(dim, config.hidden, true).init(device)),
            EncoderKind::Gru => Self::Gru(GruConfig::new(dim, config.hidden, true).init(device)),
            EncoderKind::Attention if config.blocks > 0 => {
                Self::Blocks(AttentionBlocks::new(config, len, dim, device))
            }
            EncoderKind::Attention => Self::Attention(WideAttention::new(config, len, dim, device)),
        }
    }

    /// Width of the output for windows of `len` frames of `dim` features.
    pub fn features(config: &EncoderConfig, len: usize, dim: usize) -> usize {
        match config.kind {
            EncoderKind::Mlp => len * dim,
            EncoderKind::Lstm | EncoderKind::Gru => config.hidden,
            EncoderKind::Attention => {
                let width = if config.blocks > 0 {
                    config.block_width
                } else {
                    dim
                };
                len * (width + if config.residual { dim } else { 0 })
            }
        }
    }

    /// # Shapes
    /// `[batch, L, H] -> [batch, features]`
    pub fn forward(&self, window: Tensor<3>) -> Tensor<2> {
        match self {
            Self::Flatten(_) => window.flatten(1, 2),
            Self::Lstm(lstm) => crate::fused::lstm_last(lstm, window),
            Self::Gru(gru) => crate::fused::gru_last(gru, window),
            Self::Attention(attention) => attention.forward(window),
            Self::Blocks(blocks) => blocks.forward(window),
        }
    }
}

/// Multi-head self-attention whose every head is as wide as a frame (thesis 5.1.3, "wide"
/// attention): query, key and value projections `H -> H` per head, `C` heads, their outputs
/// concatenated and projected back to `H`. Burn's `MultiHeadAttention` splits `d_model` across
/// heads instead, so it cannot express this.
///
/// # Shapes
/// `[batch, L, H] -> [batch, L * H]` (`[batch, 2 L H]` with the residual link)
#[derive(Module, Debug)]
pub struct WideAttention {
    /// All heads' query, key and value projections as one `H -> 3 C H` layer.
    qkv: Linear,
    /// `C H -> H`.
    output: Linear,
    /// Added to the window before attention; `None` without a position embedding.
    position: Option<Param<Tensor<2>>>,
    /// The fixed sinusoidal table, a constant rather than a parameter.
    fixed_position: Option<Tensor<2>>,
    heads: usize,
    residual: bool,
}

impl WideAttention {
    /// The attention layer `config` describes for windows of `len` frames of `dim` features.
    pub fn new(config: &EncoderConfig, len: usize, dim: usize, device: &Device) -> Self {
        let heads = config.heads;
        let (position, fixed_position) = positions(config.position, len, dim, device);
        Self {
            qkv: LinearConfig::new(dim, 3 * heads * dim).init(device),
            output: LinearConfig::new(heads * dim, dim).init(device),
            position,
            fixed_position,
            heads,
            residual: config.residual,
        }
    }

    /// # Shapes
    /// `[batch, L, H] -> [batch, L * H]` (`[batch, 2 L H]` with the residual link)
    pub fn forward(&self, window: Tensor<3>) -> Tensor<2> {
        let x = with_positions(window.clone(), &self.position, &self.fixed_position);
        let merged = crate::fused::wide_attention(self.qkv.forward(x), self.heads);
        let out = self.output.forward(merged).flatten(1, 2);
        if self.residual {
            Tensor::cat(vec![out, window.flatten(1, 2)], 1)
        } else {
            out
        }
    }
}

/// The position tables of `embedding` for `len` frames `width` wide: a learned one, a fixed
/// one, or neither.
fn positions(
    embedding: PositionEmbedding,
    len: usize,
    width: usize,
    device: &Device,
) -> (Option<Param<Tensor<2>>>, Option<Tensor<2>>) {
    match embedding {
        PositionEmbedding::Learned => (
            Some(
                Initializer::Normal {
                    mean: 0.0,
                    std: 0.02,
                }
                .init([len, width], device),
            ),
            None,
        ),
        PositionEmbedding::Fixed => (None, Some(sinusoidal_table(len, width, device))),
        PositionEmbedding::None => (None, None),
    }
}

/// `x` with the tables of [`positions`] added to every row.
fn with_positions(
    mut x: Tensor<3>,
    learned: &Option<Param<Tensor<2>>>,
    fixed: &Option<Tensor<2>>,
) -> Tensor<3> {
    if let Some(table) = learned {
        x = x + table.val().unsqueeze_dim(0);
    }
    if let Some(table) = fixed {
        x = x + table.clone().unsqueeze_dim(0);
    }
    x
}

/// The operations a stack of attention blocks is made of, fused or Burn's: the first for
/// training and acting, the second the reference the first is tested against.
#[derive(Clone, Copy)]
struct BlockOps {
    dense: fn(&Linear, Tensor<2>, bool) -> Tensor<2>,
    attend: fn(Tensor<3>, usize) -> Tensor<3>,
}

impl BlockOps {
    const FUSED: Self = Self {
        dense: crate::fused::dense,
        attend: crate::fused::wide_attention,
    };
    #[cfg(test)]
    const UNFUSED: Self = Self {
        dense: crate::fused::unfused_dense,
        attend: crate::fused::unfused_wide_attention,
    };

    /// `layer` on every frame of `x`, rectified when `relu`.
    ///
    /// # Shapes
    /// `[B, L, K] -> [B, L, N]`
    fn per_frame(self, layer: &Linear, x: Tensor<3>, relu: bool) -> Tensor<3> {
        let [batch, len, width] = x.dims();
        let out = (self.dense)(layer, x.reshape([batch * len, width]), relu);
        let features = out.dims()[1];
        out.reshape([batch, len, features])
    }
}

/// Transformer-style blocks of wide attention (thesis 8.3.1): the frames embedded `W` wide
/// with their positions, then N blocks, each a wide-attention sublayer (heads `W` wide) and a
/// feed-forward sublayer (`W -> 4 W -> W`, ReLU), each read through a layer normalisation and
/// added back to its input (pre-norm, which trains without a warm-up of the learning rate:
/// Xiong et al. 2020), then a last normalisation.
///
/// # Shapes
/// `[batch, L, H] -> [batch, L * W]` (`[batch, L (W + H)]` with the residual link)
#[derive(Module, Debug)]
pub struct AttentionBlocks {
    /// `H -> W`.
    embed: Linear,
    position: Option<Param<Tensor<2>>>,
    fixed_position: Option<Tensor<2>>,
    blocks: Vec<AttentionBlock>,
    norm: LayerNorm,
    residual: bool,
}

/// One block of [`AttentionBlocks`].
#[derive(Module, Debug)]
pub struct AttentionBlock {
    attention_norm: LayerNorm,
    /// `W -> 3 C W`.
    qkv: Linear,
    /// `C W -> W`.
    output: Linear,
    feed_forward_norm: LayerNorm,
    /// `W -> 4 W`.
    expand: Linear,
    /// `4 W -> W`.
    contract: Linear,
    heads: usize,
}

impl AttentionBlocks {
    /// The blocks `config` describes for windows of `len` frames of `dim` features.
    pub fn new(config: &EncoderConfig, len: usize, dim: usize, device: &Device) -> Self {
        let (width, heads) = (config.block_width, config.heads);
        let (position, fixed_position) = positions(config.position, len, width, device);
        let norm = || LayerNormConfig::new(width).init(device);
        let blocks = (0..config.blocks)
            .map(|_| AttentionBlock {
                attention_norm: norm(),
                qkv: LinearConfig::new(width, 3 * heads * width).init(device),
                output: LinearConfig::new(heads * width, width).init(device),
                feed_forward_norm: norm(),
                expand: LinearConfig::new(width, 4 * width).init(device),
                contract: LinearConfig::new(4 * width, width).init(device),
                heads,
            })
            .collect();
        Self {
            embed: LinearConfig::new(dim, width).init(device),
            position,
            fixed_position,
            blocks,
            norm: norm(),
            residual: config.residual,
        }
    }

    /// # Shapes
    /// `[batch, L, H] -> [batch, L * W]` (`[batch, L (W + H)]` with the residual link)
    pub fn forward(&self, window: Tensor<3>) -> Tensor<2> {
        self.forward_with(BlockOps::FUSED, window)
    }

    fn forward_with(&self, ops: BlockOps, window: Tensor<3>) -> Tensor<2> {
        let embedded = ops.per_frame(&self.embed, window.clone(), false);
        let mut x = with_positions(embedded, &self.position, &self.fixed_position);
        for block in &self.blocks {
            let qkv = ops.per_frame(&block.qkv, block.attention_norm.forward(x.clone()), false);
            let attended = (ops.attend)(qkv, block.heads);
            x = x.clone() + ops.per_frame(&block.output, attended, false);
            let expanded = ops.per_frame(
                &block.expand,
                block.feed_forward_norm.forward(x.clone()),
                true,
            );
            x = x.clone() + ops.per_frame(&block.contract, expanded, false);
        }
        let out = self.norm.forward(x).flatten(1, 2);
        if self.residual {
            Tensor::cat(vec![out, window.flatten(1, 2)], 1)
        } else {
            out
        }
    }
}

/// The sinusoidal position table of Vaswani et al. (2017), `[len, dim]`; works for odd `dim`
/// (Burn's `PositionalEncoding` needs an even one, and frames here are often 3 wide).
fn sinusoidal_table(len: usize, dim: usize, device: &Device) -> Tensor<2> {
    let mut table = Vec::with_capacity(len * dim);
    for pos in 0..len {
        for i in 0..dim {
            let rate = 10_000f64.powf((2 * (i / 2)) as f64 / dim as f64);
            let angle = pos as f64 / rate;
            table.push(if i % 2 == 0 { angle.sin() } else { angle.cos() } as f32);
        }
    }
    Tensor::from_data(TensorData::new(table, [len, dim]), device)
}

/// Dense ReLU layers, then a linear output layer.
///
/// # Shapes
/// `[batch, input] -> [batch, output]`
#[derive(Module, Debug)]
pub struct Dense {
    hidden: Vec<Linear>,
    out: Linear,
}

impl Dense {
    /// `layers` hidden layers of `width`, then `input`/`width -> output`.
    pub fn new(input: usize, width: usize, layers: usize, output: usize, device: &Device) -> Self {
        let mut hidden = Vec::with_capacity(layers);
        let mut from = input;
        for _ in 0..layers {
            hidden.push(LinearConfig::new(from, width).init(device));
            from = width;
        }
        Self {
            hidden,
            out: LinearConfig::new(from, output).init(device),
        }
    }

    /// # Shapes
    /// `[batch, input] -> [batch, output]`
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let x = self
            .hidden
            .iter()
            .fold(x, |x, layer| crate::fused::dense(layer, x, true));
        crate::fused::dense(&self.out, x, false)
    }
}

/// A whole network: the sequence part, then dense layers, with optional inputs (the critics'
/// action) joined between the two.
///
/// # Shapes
/// window `[batch, L, H]`, joined `[batch, J]` -> `[batch, output]`
#[derive(Module, Debug)]
pub struct Network {
    pub(crate) sequence: Sequence,
    head: Dense,
}

impl Network {
    /// A network for windows of `len` frames of `dim` features, `joined` extra inputs after the
    /// sequence layer and `output` outputs.
    pub fn new(
        config: &EncoderConfig,
        len: usize,
        dim: usize,
        joined: usize,
        output: usize,
        device: &Device,
    ) -> Self {
        let features = Sequence::features(config, len, dim) + joined;
        Self {
            sequence: Sequence::new(config, len, dim, device),
            head: Dense::new(features, config.hidden, config.layers, output, device),
        }
    }

    /// # Shapes
    /// `[batch, L, H]`, `Some([batch, J])` -> `[batch, output]`
    pub fn forward(&self, window: Tensor<3>, joined: Option<Tensor<2>>) -> Tensor<2> {
        self.head(self.features(window), joined)
    }

    /// The sequence part alone: what [`Network::head`] reads.
    ///
    /// # Shapes
    /// `[batch, L, H] -> [batch, features]`
    pub fn features(&self, window: Tensor<3>) -> Tensor<2> {
        self.sequence.forward(window)
    }

    /// The dense part on features from [`Network::features`], with the joined inputs.
    ///
    /// # Shapes
    /// `[batch, features]`, `Some([batch, J])` -> `[batch, output]`
    pub fn head(&self, features: Tensor<2>, joined: Option<Tensor<2>>) -> Tensor<2> {
        let features = match joined {
            Some(extra) => Tensor::cat(vec![features, extra], 1),
            None => features,
        };
        self.head.forward(features)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fused::tests::assert_matches_burn;

    #[test]
    fn stacked_attention_blocks_match_burns_output_and_gradients() {
        let device = Device::flex().autodiff();
        let _draws = crate::seeded(&device, 23);
        for (blocks, [batch, len, dim, width], residual) in [
            (1, [4, 1, 3, 4], false),
            (2, [6, 7, 3, 5], true),
            (4, [3, 16, 2, 8], false),
            (2, [150, 4, 3, 6], false),
        ] {
            let config = EncoderConfig {
                kind: EncoderKind::Attention,
                heads: 2,
                residual,
                blocks,
                block_width: width,
                ..Default::default()
            };
            let stack = AttentionBlocks::new(&config, len, dim, &device);
            let features = len * (width + if residual { dim } else { 0 });
            // The embedding and the last normalisation, and per block two normalisations and
            // four layers, two tensors each.
            let parameters = 4 + 12 * blocks;
            assert_matches_burn(
                &stack,
                |s, w| s.forward_with(BlockOps::FUSED, w),
                |s, w| s.forward_with(BlockOps::UNFUSED, w),
                [batch, len, dim, features],
                parameters,
            );
        }
    }
}
