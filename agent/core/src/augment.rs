//! DrQ-v2's random shift: replicate-pad by `pad` pixels, then crop back at an integer offset in
//! [-pad, pad] on each axis, per sample. Written as a gather of clamped indices, which is exactly
//! the crop of the replicate-padded image (DrQ-v2 gets the same with an integer grid_sample).
use tch::{Kind, Tensor};

/// Shifts `x` [B, C, H, W] by `shifts` [B, 2] (i64, (dy, dx), each in [-pad, pad]):
/// out[b, c, i, j] = x[b, c, clamp(i + dy, 0, H-1), clamp(j + dx, 0, W-1)].
pub fn random_shift(x: &Tensor, shifts: &Tensor) -> Tensor {
    let (b, c, h, w) = x.size4().expect("random_shift takes [B, C, H, W]");
    let dev = x.device();
    let shifts = shifts.to_device(dev).to_kind(Kind::Int64);
    let dy = shifts.select(1, 0).view([b, 1]);
    let dx = shifts.select(1, 1).view([b, 1]);
    let rows = (Tensor::arange(h, (Kind::Int64, dev)).view([1, h]) + dy).clamp(0, h - 1);
    let cols = (Tensor::arange(w, (Kind::Int64, dev)).view([1, w]) + dx).clamp(0, w - 1);
    let rows = rows.view([b, 1, h, 1]).expand([b, c, h, w], false);
    let cols = cols.view([b, 1, 1, w]).expand([b, c, h, w], false);
    x.gather(2, &rows, false).gather(3, &cols, false)
}
