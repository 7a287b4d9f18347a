//! The dormant ratio of section 3.3 (Sokar et al. 2023): neuron i of layer l scores
//! s_i = E|h_i| / ((1/N_l) sum_k E|h_k|) over a batch; it is dormant when s_i <= tau; the ratio is
//! the dormant count over all neurons of the counted layers.
use tch::{Kind, Tensor};

/// The dormant ratio of `layers` (activations, each [B, N_l]) at threshold `tau`. A layer whose
/// activations are all zero counts as wholly dormant.
pub fn dormant_ratio(layers: &[Tensor], tau: f64) -> f64 {
    let (mut dormant, mut total) = (0i64, 0i64);
    for h in layers {
        let e = h.detach().abs().mean_dim(0, false, Kind::Double);
        let n = e.size()[0];
        let avg = e.mean(Kind::Double).double_value(&[]);
        total += n;
        if avg <= 0.0 || !avg.is_finite() {
            dormant += n;
            continue;
        }
        dormant += (e / avg).le(tau).sum(Kind::Int64).int64_value(&[]);
    }
    if total == 0 {
        0.0
    } else {
        dormant as f64 / total as f64
    }
}
