//! DrQ-v2's random shift: replicate-pad by `pad` pixels, then crop back at an integer offset in
//! [-pad, pad] on each axis, per sample. Written as one gather of clamped indices over the
//! flattened image, which is exactly the crop of the replicate-padded image (DrQ-v2 gets the same
//! with an integer grid_sample); it works on any kind, so pixels are shifted as uint8.
use tch::{Kind, Tensor};

/// Shifts `x` [B, C, H, W] by `shifts` [B, 2] (i64, (dy, dx), each in [-pad, pad]):
/// out[b, c, i, j] = x[b, c, clamp(i + dy, 0, H-1), clamp(j + dx, 0, W-1)].
pub fn random_shift(x: &Tensor, shifts: &Tensor) -> Tensor {
    let (b, c, h, w) = x.size4().expect("random_shift takes [B, C, H, W]");
    let dev = x.device();
    let shifts = shifts.to_device(dev).to_kind(Kind::Int64);
    let dy = shifts.select(1, 0).view([b, 1, 1]);
    let dx = shifts.select(1, 1).view([b, 1, 1]);
    let rows = (Tensor::arange(h, (Kind::Int64, dev)).view([1, h, 1]) + dy).clamp(0, h - 1);
    let cols = (Tensor::arange(w, (Kind::Int64, dev)).view([1, 1, w]) + dx).clamp(0, w - 1);
    // Flat source index of every output pixel, [B, 1, H * W], shared by the channels.
    let idx = (rows * w + cols)
        .view([b, 1, h * w])
        .expand([b, c, h * w], false);
    x.contiguous()
        .view([b, c, h * w])
        .gather(2, &idx, false)
        .view([b, c, h, w])
}
