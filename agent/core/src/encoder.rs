//! The DrQ-v2 encoder: x/255 - 0.5, conv 3x3 stride 2, then three conv 3x3 stride 1, ReLU after
//! each, flattened. Its output size is computed from the observation shape. With `precision =
//! bf16` the convolutions and the trunks' first Linear ([`trunk_linear`]) run in bfloat16.
use tch::{nn, Device, Kind, Tensor};

use crate::config::Precision;
use crate::{Error, ObsSpec, Result};

/// The smallest image height and width the encoder takes: side 15 gives a 1x1 output map.
pub const MIN_IMAGE_SIDE: usize = 15;

/// The strides of the four convolutions.
const STRIDES: [i64; 4] = [2, 1, 1, 1];

/// The first Linear of a trunk on the encoder output `h`: in bfloat16 when `h` is (the weights
/// cast per pass, so the gradient reaches the float32 weights through the cast), the result in
/// the weights' kind either way.
pub fn trunk_linear(h: &Tensor, lin: &nn::Linear) -> Tensor {
    if h.kind() == Kind::BFloat16 {
        let w = lin.ws.to_kind(Kind::BFloat16);
        let b = lin.bs.as_ref().map(|b| b.to_kind(Kind::BFloat16));
        h.linear(&w, b.as_ref()).to_kind(lin.ws.kind())
    } else {
        h.apply(lin)
    }
}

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
    /// Run the convolutions in bfloat16 (weights cast per pass; gradients reach the float32
    /// weights through the cast) and give the output in bfloat16, for [`trunk_linear`].
    pub bf16: bool,
}

/// Whether `device` computes bfloat16 natively: a CUDA GPU, or a CPU whose flags
/// (/proc/cpuinfo) have `avx512_bf16` or `amx_bf16`. Elsewhere bf16 is emulated, slower than fp32.
pub fn native_bf16(device: Device) -> bool {
    match device {
        Device::Cpu => std::fs::read_to_string("/proc/cpuinfo").is_ok_and(|s| {
            s.lines()
                .filter(|l| l.starts_with("flags"))
                .take(1)
                .any(|l| {
                    l.split_whitespace()
                        .any(|f| f == "avx512_bf16" || f == "amx_bf16")
                })
        }),
        _ => true,
    }
}

/// The precision an encoder on `device` runs at for the requested one: bf16 only where the
/// device has it (with a warning where it does not).
pub fn effective_precision(requested: Precision, device: Device) -> Precision {
    match requested {
        Precision::Bf16 if !native_bf16(device) => {
            tracing::warn!(
                "precision bf16: this CPU has neither avx512_bf16 nor amx_bf16 in its flags, so \
                 bf16 would be emulated (slower than fp32): running fp32"
            );
            Precision::Fp32
        }
        p => p,
    }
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
            conv3x3(p / "conv0", in_channels, channels, STRIDES[0]),
            conv3x3(p / "conv1", channels, channels, STRIDES[1]),
            conv3x3(p / "conv2", channels, channels, STRIDES[2]),
            conv3x3(p / "conv3", channels, channels, STRIDES[3]),
        ];
        let repr_dim = channels * output_side(height) * output_side(width);
        Encoder {
            convs,
            repr_dim,
            channels_last: false,
            bf16: false,
        }
    }

    /// Encodes pixels in [0, 255] (uint8 or float) of shape [B, C, H, W] to [B, repr_dim], in
    /// the kind of the encoder's weights, or in bfloat16 when `bf16` is on (the trunks take it
    /// so: [`trunk_linear`]).
    ///
    /// The normalization x/255 - 0.5 is folded into the first conv, which has no padding:
    /// conv(x/255 - 0.5, W) + b = conv(x, W/255) + (b - 0.5 sum W), so the pixels go into it as
    /// they are, with no pass over the image to scale them.
    pub fn forward(&self, obs: &Tensor) -> Tensor {
        let kind = self.convs[0].ws.kind();
        // bf16 only from float32: a float64 agent (the reference tests) stays float64.
        let bf16 = self.bf16 && kind == Kind::Float;
        let conv_kind = if bf16 { Kind::BFloat16 } else { kind };
        // The layout is changed while the pixels are still uint8 (a quarter of the bytes);
        // the conversion keeps it.
        let mut x = if self.channels_last {
            crate::adam::channels_last(obs)
        } else {
            obs.shallow_clone()
        }
        .to_kind(conv_kind);
        for (i, (c, stride)) in self.convs.iter().zip(STRIDES).enumerate() {
            let (mut w, mut b) = (
                c.ws.shallow_clone(),
                c.bs.as_ref().map(Tensor::shallow_clone),
            );
            if i == 0 {
                b = b.map(|b| b - c.ws.sum_dim_intlist(&[1i64, 2, 3][..], false, kind) * 0.5);
                w = &c.ws * (1.0 / 255.0);
            }
            if bf16 {
                w = w.to_kind(Kind::BFloat16);
                b = b.map(|b| b.to_kind(Kind::BFloat16));
            }
            x = x.conv2d(&w, b.as_ref(), [stride, stride], [0, 0], [1, 1], 1);
            // The flatten below orders the output as [C, H, W] (the trunks' columns), a copy of
            // a channels-last map. Made before the last ReLU, it hands that ReLU's backward an
            // output in the layout of its gradient: with the two layouts mixed, ReLU's backward
            // took about 4x as long (docs/benchmarks.md). relu(copy(x)) = copy(relu(x)).
            if i == STRIDES.len() - 1 && self.channels_last {
                x = x.contiguous();
            }
            // In place: a conv's backward needs its input, not its output, and ReLU's backward
            // needs only its output.
            x = x.relu_();
        }
        x.flatten(1, -1)
    }
}
