//! The DrQ-v2 encoder: x/255 - 0.5, conv 3x3 stride 2, then three conv 3x3 stride 1, ReLU after
//! each, flattened. Its output size is computed from the observation shape.
use tch::{nn, Tensor};

/// Orthogonal init with ReLU gain for convs and zero biases, as DrQ-v2's `weight_init`.
pub(crate) fn conv_config(stride: i64) -> nn::ConvConfig {
    nn::ConvConfig {
        stride,
        ws_init: nn::Init::Orthogonal { gain: 2f64.sqrt() },
        bs_init: nn::Init::Const(0.0),
        ..Default::default()
    }
}

/// The conv encoder f_xi of the paper.
#[derive(Debug)]
pub struct Encoder {
    convs: Vec<nn::Conv2D>,
    /// Length of the flattened output (32 * 35 * 35 = 39200 for 9x84x84).
    pub repr_dim: i64,
}

/// Side of the encoder's output map for an input side `s`: (s - 3) / 2 + 1, then minus 2 three times.
pub fn output_side(s: i64) -> i64 {
    (s - 3) / 2 + 1 - 6
}

impl Encoder {
    /// An encoder for `in_channels` x `height` x `width` inputs with `channels` filters per conv.
    pub fn new(p: &nn::Path, in_channels: i64, height: i64, width: i64, channels: i64) -> Encoder {
        let convs = vec![
            nn::conv2d(p / "conv0", in_channels, channels, 3, conv_config(2)),
            nn::conv2d(p / "conv1", channels, channels, 3, conv_config(1)),
            nn::conv2d(p / "conv2", channels, channels, 3, conv_config(1)),
            nn::conv2d(p / "conv3", channels, channels, 3, conv_config(1)),
        ];
        let repr_dim = channels * output_side(height) * output_side(width);
        Encoder { convs, repr_dim }
    }

    /// Encodes float pixels in [0, 255] of shape [B, C, H, W] to [B, repr_dim].
    pub fn forward(&self, obs: &Tensor) -> Tensor {
        let mut x = obs / 255.0 - 0.5;
        for c in &self.convs {
            x = x.apply(c).relu();
        }
        x.flatten(1, -1)
    }
}
