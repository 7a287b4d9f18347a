//! The consistency loss alone (eq. 7, EMA target) teaches the one-step policy a known
//! distribution: a two-mode mixture, used as the proxy of L_c, must come back out of one-step
//! sampling with its mean, its spread and its heavier mode.
//!
//! It also measures how long that takes from a fresh network (docs/log/2026-12-13-learning-test-and-gpu-check.md):
//! `CT_STEPS=10001 CT_LR=3e-4 cargo test --release -p cp3er-agent --test consistency_learns -- --nocapture`
//! prints the sampled distribution every 500 updates.
use cp3er_agent::agent::soft_update;
use cp3er_agent::config::{ActorInput, Config};
use cp3er_agent::consistency::{consistency_loss, ConsistencyPolicy, Schedule};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{nn, nn::OptimizerConfig, Device, Kind, Tensor};

/// The proxy: 0.7 at -0.5 and 0.3 at +0.5, each with sd 0.05 (mean -0.2, sd 0.461).
const MODES: [(f64, f64); 2] = [(-0.5, 0.7), (0.5, 0.3)];
const MODE_SD: f64 = 0.05;

fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

fn draw(rng: &mut ChaCha8Rng, b: i64) -> Tensor {
    let v: Vec<f32> = (0..b)
        .map(|_| {
            let c = if rng.random::<f64>() < MODES[0].1 {
                MODES[0].0
            } else {
                MODES[1].0
            };
            let (u1, u2): (f64, f64) = (1.0 - rng.random::<f64>(), rng.random());
            let n = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
            (c + MODE_SD * n) as f32
        })
        .collect();
    Tensor::from_slice(&v).view([b, 1])
}

/// Of `n` one-step samples: (mean, sd, mass within 0.15 of -0.5, of +0.5, within 0.2 of 0).
fn stats(pi: &ConsistencyPolicy, n: i64) -> (f64, f64, f64, f64, f64) {
    let opts = (Kind::Float, Device::Cpu);
    let s = tch::no_grad(|| pi.sample(&Tensor::ones([n, 1], opts), &Tensor::randn([n, 1], opts)));
    let v: Vec<f64> = Vec::<f32>::try_from(s.view([-1]))
        .expect("f32 samples")
        .into_iter()
        .map(f64::from)
        .collect();
    let frac = |f: &dyn Fn(f64) -> bool| v.iter().filter(|&&x| f(x)).count() as f64 / n as f64;
    let mean = v.iter().sum::<f64>() / n as f64;
    let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
    (
        mean,
        sd,
        frac(&|x| (x + 0.5).abs() < 0.15),
        frac(&|x| (x - 0.5).abs() < 0.15),
        frac(&|x| x.abs() < 0.2),
    )
}

#[test]
fn consistency_loss_alone_learns_a_bimodal_distribution() {
    tch::set_num_threads(1);
    tch::manual_seed(0);
    let steps: usize = env_or("CT_STEPS", 5000);
    let lr: f64 = env_or("CT_LR", 1e-3);
    let cfg = {
        let mut c = Config::default();
        c.method.hidden_dim = 128;
        c.method.actor_input = ActorInput::Raw;
        c
    };
    let b = 256i64;
    let vs = nn::VarStore::new(Device::Cpu);
    let pi = ConsistencyPolicy::new(&vs.root(), &cfg, 1, 1);
    let mut tvs = nn::VarStore::new(Device::Cpu);
    let target = ConsistencyPolicy::new(&tvs.root(), &cfg, 1, 1);
    tvs.copy(&vs).expect("same variables");
    tvs.freeze();
    let mut opt = nn::Adam::default().build(&vs, lr).expect("adam");
    let sched = Schedule::new(&cfg);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let cond = Tensor::ones([b, 1], (Kind::Float, Device::Cpu));
    let before = stats(&pi, 4000);
    for step in 1..=steps {
        let a = draw(&mut rng, b);
        let k: Vec<i64> = (0..b)
            .map(|_| rng.random_range(0..cfg.method.num_noise_levels as i64 - 1))
            .collect();
        let z = Tensor::randn([b, 1], (Kind::Float, Device::Cpu));
        let loss = consistency_loss((&pi, &cond), (&target, &cond), &sched, &a, &k, &z);
        opt.backward_step(&loss);
        // The EMA target of Algorithm 3, rate tau.
        soft_update(&tvs, &vs, cfg.method.tau);
        if step % 500 == 0 {
            let (m, sd, l, r, gap) = stats(&pi, 2000);
            eprintln!("step {step}: mean {m:.3} sd {sd:.3} near -0.5 {l:.3} near +0.5 {r:.3} near 0 {gap:.3}");
        }
    }
    let (m, sd, l, r, gap) = stats(&pi, 4000);
    eprintln!("before: {before:?}\nafter {steps}: mean {m:.3} sd {sd:.3} modes {l:.3} {r:.3} gap {gap:.3}");
    // A fresh policy puts every action near one point: the checks below fail for it.
    assert!(before.1 < 0.1, "untrained sd {}", before.1);
    let want_mean = MODES[0].0 * MODES[0].1 + MODES[1].0 * MODES[1].1;
    assert!((m - want_mean).abs() < 0.05, "mean {m} against {want_mean}");
    assert!((0.3..0.6).contains(&sd), "sd {sd} against 0.461");
    assert!((0.4..0.85).contains(&l), "mass near -0.5: {l} against 0.7");
    assert!((0.08..0.45).contains(&r), "mass near +0.5: {r} against 0.3");
    assert!(
        l > 1.5 * r,
        "the heavier mode must stay heavier: {l} against {r}"
    );
    // Two modes, not one blob between them: the gap holds less density than the lighter mode.
    assert!(
        gap / 0.4 < r / 0.3,
        "density near 0 {} against near +0.5 {}",
        gap / 0.4,
        r / 0.3
    );
}
