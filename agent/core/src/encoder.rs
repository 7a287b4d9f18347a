//! The DrQ-v2 encoder: x/255 - 0.5, conv 3x3 stride 2, then three conv 3x3 stride 1, ReLU after
//! each, flattened. Its output size is computed from the observation shape.
use tch::{nn, Device, Tensor};

use crate::{Error, ObsSpec, Result};

/// The smallest image height and width the encoder takes: side 15 gives a 1x1 output map.
pub const MIN_IMAGE_SIDE: usize = 15;

/// A 3x3 conv with DrQ-v2's `weight_init`: orthogonal weights with ReLU gain, zero biases.
/// (tch's `Init::Orthogonal` as a creation init returns the flattened matrix, so the weight is
/// re-initialized in place, which keeps its 4-d shape.)
fn conv3x3(p: nn::Path, i: i64, o: i64, stride: i64) -> nn::Conv2D {
    let cfg = nn::ConvConfig {
        stride,
        bs_init: nn::Init::Const(0.0),
        ..Default::default()
    };
    let mut c = nn::conv2d(p, i, o, 3, cfg);
    nn::Init::Orthogonal { gain: 2f64.sqrt() }.set(&mut c.ws);
    c
}

/// The conv encoder f_xi of the paper.
#[derive(Debug)]
pub struct Encoder {
    convs: Vec<nn::Conv2D>,
    /// Length of the flattened output (32 * 35 * 35 = 39200 for 9x84x84).
    pub repr_dim: i64,
    /// Run the convolutions on channels-last (NHWC) tensors: the same values, another layout.
    pub channels_last: bool,
}

/// Side of the encoder's output map for an input side `s`: (s - 3) / 2 + 1, then minus 2 three times.
pub fn output_side(s: i64) -> i64 {
    (s - 3) / 2 + 1 - 6
}

impl Encoder {
    /// The encoder of an observation spec and the length of what the networks after it see:
    /// for pixels an encoder (channels-last on the CPU) and its `repr_dim`, for states none and
    /// the state's length. Images under [`MIN_IMAGE_SIDE`] are an error, not an empty output.
    pub fn for_spec(
        p: &nn::Path,
        spec: ObsSpec,
        channels: usize,
        device: Device,
    ) -> Result<(Option<Encoder>, i64)> {
        match (spec.pixels, spec.state_dim) {
            (Some((c, h, w)), _) => {
                // The stride-2 conv and three 3x3 convs leave (s - 3) / 2 - 5 pixels per side.
                if h < MIN_IMAGE_SIDE || w < MIN_IMAGE_SIDE || c == 0 {
                    return Err(Error::ObsSpec(format!(
                        "pixels of {c}x{h}x{w}: height and width must be >= {MIN_IMAGE_SIDE} \
                         (the encoder's output would be empty) and channels >= 1"
                    )));
                }
                let mut e = Encoder::new(p, c as i64, h as i64, w as i64, channels as i64);
                // Channels-last convs measured about 30% faster on the CPU (docs/benchmarks.md);
                // on CUDA the layout stays NCHW until a GPU measurement says otherwise.
                e.channels_last = device == Device::Cpu;
                let r = e.repr_dim;
                Ok((Some(e), r))
            }
            (None, Some(d)) if d > 0 => Ok((None, d as i64)),
            _ => Err(Error::ObsSpec("need pixels or a state_dim > 0".into())),
        }
    }

    /// An encoder for `in_channels` x `height` x `width` inputs with `channels` filters per conv.
    pub fn new(p: &nn::Path, in_channels: i64, height: i64, width: i64, channels: i64) -> Encoder {
        let convs = vec![
            conv3x3(p / "conv0", in_channels, channels, 2),
            conv3x3(p / "conv1", channels, channels, 1),
            conv3x3(p / "conv2", channels, channels, 1),
            conv3x3(p / "conv3", channels, channels, 1),
        ];
        let repr_dim = channels * output_side(height) * output_side(width);
        Encoder {
            convs,
            repr_dim,
            channels_last: false,
        }
    }

    /// Encodes float pixels in [0, 255] of shape [B, C, H, W] to [B, repr_dim].
    pub fn forward(&self, obs: &Tensor) -> Tensor {
        let mut x = obs / 255.0 - 0.5;
        if self.channels_last {
            x = crate::adam::channels_last(&x);
        }
        for c in &self.convs {
            // In place: a conv's backward needs its input, not its output, and ReLU's backward
            // needs only its output.
            x = x.apply(c).relu_();
        }
        x.flatten(1, -1)
    }
}
