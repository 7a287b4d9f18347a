//! All randomness of the agent comes from one seeded ChaCha stream whose state is checkpointed,
//! so a run continues exactly after a load. Noise is drawn on the CPU and moved to the device.
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

/// The agent's random number generator.
pub type AgentRng = ChaCha8Rng;

/// A new generator from a seed.
pub fn rng_from_seed(seed: u64) -> AgentRng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// The state of a generator as text: seed (hex), stream, word position.
pub fn rng_state(rng: &AgentRng) -> String {
    let seed: String = rng.get_seed().iter().map(|b| format!("{b:02x}")).collect();
    format!("{seed}:{}:{}", rng.get_stream(), rng.get_word_pos())
}

/// Rebuilds a generator from [`rng_state`]'s text.
pub fn rng_from_state(s: &str) -> Option<AgentRng> {
    let mut it = s.split(':');
    let hex = it.next()?;
    let stream: u64 = it.next()?.parse().ok()?;
    let pos: u128 = it.next()?.parse().ok()?;
    if hex.len() != 64 {
        return None;
    }
    let mut seed = [0u8; 32];
    for (i, b) in seed.iter_mut().enumerate() {
        *b = u8::from_str_radix(hex.get(2 * i..2 * i + 2)?, 16).ok()?;
    }
    let mut rng = ChaCha8Rng::from_seed(seed);
    rng.set_stream(stream);
    rng.set_word_pos(pos);
    Some(rng)
}

/// `n` standard normal draws (Box-Muller).
pub fn normals(rng: &mut AgentRng, n: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(n + 1);
    while out.len() < n {
        // u1 in (0, 1] so the log is finite.
        let u1: f64 = 1.0 - rng.random::<f64>();
        let u2: f64 = rng.random::<f64>();
        let r = (-2.0 * u1.ln()).sqrt();
        let th = std::f64::consts::TAU * u2;
        out.push((r * th.cos()) as f32);
        out.push((r * th.sin()) as f32);
    }
    out.truncate(n);
    out
}

/// `n` draws uniform in [lo, hi).
pub fn uniforms(rng: &mut AgentRng, n: usize, lo: f32, hi: f32) -> Vec<f32> {
    (0..n)
        .map(|_| lo + (hi - lo) * rng.random::<f32>())
        .collect()
}

/// `n` integers uniform in [lo, hi].
pub fn ints(rng: &mut AgentRng, n: usize, lo: i64, hi: i64) -> Vec<i64> {
    (0..n).map(|_| rng.random_range(lo..=hi)).collect()
}

/// A host vector as a tensor of `shape` and `kind` on `device`.
pub fn to_tensor(v: &[f32], shape: &[i64], kind: Kind, device: Device) -> Tensor {
    Tensor::from_slice(v)
        .view(shape)
        .to_kind(kind)
        .to_device(device)
}
