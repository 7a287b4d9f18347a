//! Noise levels, scalings, MoG density, random shift and dormant ratio against closed forms and
//! hand-computed values.
use cp3er_agent::augment::random_shift;
use cp3er_agent::consistency::{
    c_in, c_out, c_skip, karras_sigmas, loss_weight, mish, time_of, ConsistencyPolicy,
};
use cp3er_agent::critic::{Critic, Mog};
use cp3er_agent::dormant::dormant_ratio;
use cp3er_agent::{Agent, Config, CriticKind, ObsSpec};
use tch::{nn, Device, Kind, Tensor};

fn t2(v: &[f64], r: i64, c: i64) -> Tensor {
    Tensor::from_slice(v).view([r, c])
}

/// The one-exp mish and its attached gradient against x tanh(ln(1 + e^x)) and its derivative in
/// f64, and against libtorch's own mish kernels in f32.
#[test]
fn mish_matches_closed_form_and_libtorch() {
    let xs: Vec<f64> = (-400..=400)
        .map(|i| i as f64 * 0.075)
        .chain([
            -200.0, -90.0, -1e-3, 0.0, 1e-3, 19.99, 20.0, 20.01, 45.0, 1e4,
        ])
        .collect();
    let sp = |x: f64| if x > 30.0 { x } else { x.exp().ln_1p() };
    let sig = |x: f64| 1.0 / (1.0 + (-x).exp());
    let want: Vec<f64> = xs.iter().map(|&x| x * sp(x).tanh()).collect();
    let dwant: Vec<f64> = xs
        .iter()
        .map(|&x| sp(x).tanh() + x * (1.0 - sp(x).tanh().powi(2)) * sig(x))
        .collect();
    let x = Tensor::from_slice(&xs).set_requires_grad(true);
    let y = mish(&x);
    y.sum(Kind::Double).backward();
    let (got, dgot) = (
        Vec::<f64>::try_from(y.detach()).expect("values"),
        Vec::<f64>::try_from(x.grad()).expect("grads"),
    );
    for i in 0..xs.len() {
        assert!(
            (got[i] - want[i]).abs() <= 1e-12 * want[i].abs().max(1.0),
            "mish({}) = {} against {}",
            xs[i],
            got[i],
            want[i]
        );
        assert!(
            (dgot[i] - dwant[i]).abs() <= 1e-12,
            "mish'({}) = {} against {}",
            xs[i],
            dgot[i],
            dwant[i]
        );
    }
    // No gradient asked: the value alone, the same as with one.
    let plain = tch::no_grad(|| mish(&Tensor::from_slice(&xs)));
    assert_eq!(Vec::<f64>::try_from(plain).expect("values"), got);
    // f32, against libtorch's kernels: within a few ulps of their value and gradient.
    let mut x32 = Tensor::from_slice(&xs)
        .to_kind(Kind::Float)
        .set_requires_grad(true);
    let ours = mish(&x32);
    ours.sum(Kind::Float).backward();
    let g_ours = x32.grad().copy();
    x32.zero_grad();
    let theirs = x32.mish();
    theirs.sum(Kind::Float).backward();
    let close = |a: &Tensor, b: &Tensor, what: &str| {
        let err = (a - b).abs() - b.abs() * 1e-6;
        let worst = err.max().double_value(&[]);
        assert!(worst <= 1e-6, "{what}: off by {worst} beyond 1e-6 relative");
    };
    close(&ours.detach(), &theirs.detach(), "f32 value");
    close(&g_ours, &x32.grad(), "f32 gradient");
}

#[test]
fn karras_levels_match_closed_form() {
    let s = karras_sigmas(40, 0.002, 80.0, 7.0);
    assert_eq!(s.len(), 40);
    assert!((s[0] - 80.0).abs() < 1e-12);
    assert!((s[39] - 0.002).abs() < 1e-15);
    // k = 20: (80^(1/7) + 20/39 (0.002^(1/7) - 80^(1/7)))^7, by hand: 80^(1/7) = 1.870122,
    // 0.002^(1/7) = 0.411560, so s_20 = (1.122141)^7 = 2.2404.
    let a = 80f64.powf(1.0 / 7.0);
    let b = 0.002f64.powf(1.0 / 7.0);
    assert!(
        (a - 1.870_122_3).abs() < 1e-6 && (b - 0.411_559_7).abs() < 1e-6,
        "{a} {b}"
    );
    let want = (a + 20.0 / 39.0 * (b - a)).powi(7);
    assert!(
        (s[20] - want).abs() < 1e-12 && (s[20] - 2.240_44).abs() < 1e-4,
        "{}",
        s[20]
    );
    assert!(
        s.windows(2).all(|w| w[0] > w[1]),
        "levels decrease from sigma_max to sigma_min"
    );
}

#[test]
fn boundary_scalings() {
    let (smin, sd) = (0.002, 0.5);
    assert_eq!(c_skip(smin, smin, sd), 1.0);
    assert_eq!(c_out(smin, smin, sd), 0.0);
    // s = smin + 0.5: c_skip = 0.25 / (0.25 + 0.25) = 0.5.
    assert!((c_skip(0.502, smin, sd) - 0.5).abs() < 1e-15);
    // c_out(0.502) = 0.5 * 0.5 / sqrt(0.502^2 + 0.25) = 0.25 / 0.708519...
    assert!((c_out(0.502, smin, sd) - 0.25 / (0.252_004f64 + 0.25).sqrt()).abs() < 1e-15);
    assert!((c_in(0.0, sd) - 2.0).abs() < 1e-15);
    assert!((c_in(80.0, sd) - 1.0 / 6400.25f64.sqrt()).abs() < 1e-15);
    assert!((loss_weight(0.5, sd) - 8.0).abs() < 1e-12);
    assert!((time_of(1.0)).abs() < 1e-12);
    assert!((time_of(std::f64::consts::E) - 250.0).abs() < 1e-9);
}

#[test]
fn denoiser_is_identity_at_sigma_min() {
    // c_skip(smin) = 1, c_out(smin) = 0: D(x, smin) = clamp(x, -1, 1) whatever F computes.
    let cfg = Config::preset("tiny").unwrap();
    let vs = nn::VarStore::new(Device::Cpu);
    let pol = ConsistencyPolicy::new(&vs.root(), &cfg, 7, 3);
    let h = Tensor::randn([5, 7], (Kind::Float, Device::Cpu));
    let x = Tensor::randn([5, 3], (Kind::Float, Device::Cpu)) * 0.7;
    let sigma = Tensor::full([5, 1], cfg.method.sigma_min, (Kind::Float, Device::Cpu));
    let d = pol.denoise(&pol.condition(&h), &x, &sigma);
    let diff = (d - x.clamp(-1.0, 1.0)).abs().max().double_value(&[]);
    assert!(diff < 1e-6, "{diff}");
    // A one-step sample lies in the action box.
    let a = pol.sample(
        &pol.condition(&h),
        &Tensor::randn([5, 3], (Kind::Float, Device::Cpu)),
    );
    assert!(a.abs().max().double_value(&[]) <= 1.0);
}

#[test]
fn mog_density_mean_and_sampling_by_hand() {
    // Two components: w = (0.25, 0.75), mu = (0, 2), sigma = (1, 0.5).
    let m = Mog {
        mu: t2(&[0.0, 2.0], 1, 2),
        sigma: t2(&[1.0, 0.5], 1, 2),
        log_w: t2(&[0.25f64.ln(), 0.75f64.ln()], 1, 2),
    };
    assert!((m.mean().double_value(&[0, 0]) - 1.5).abs() < 1e-12);
    // Var = 0.25 (1 + 0) + 0.75 (0.25 + 4) - 1.5^2 = 3.4375 - 2.25.
    assert!((m.variance().double_value(&[0, 0]) - 1.1875).abs() < 1e-12);
    // p(1) = 0.25 N(1; 0, 1) + 0.75 N(1; 2, 0.5)
    //      = 0.25 * 0.24197072452 + 0.75 * 0.79788456080 * e^-2 = 0.06049268113 + 0.08098644977.
    let lp = m.log_prob(&t2(&[1.0, 2.0], 1, 2));
    let p1: f64 = 0.060_492_681_13 + 0.080_986_449_77;
    assert!(
        (lp.double_value(&[0, 0]) - p1.ln()).abs() < 1e-9,
        "{}",
        lp.double_value(&[0, 0])
    );
    // p(2) = 0.25 * 0.0539909665 + 0.75 * 0.7978845608.
    let p2 = 0.25 * 0.053_990_966_513 + 0.75 * 0.797_884_560_803;
    assert!((lp.double_value(&[0, 1]) - f64::ln(p2)).abs() < 1e-9);
    // Inverse-CDF sampling: u < 0.25 picks component 0, else 1.
    let s = m.sample(
        &t2(&[0.1, 0.3, 0.9, 0.2499], 1, 4),
        &t2(&[1.0, 0.0, -2.0, 0.5], 1, 4),
    );
    let got = Vec::<f64>::try_from(s.flatten(0, -1)).unwrap();
    assert_eq!(got, vec![1.0, 2.0, 1.0, 0.5]);
}

#[test]
fn twin_q_critic_takes_the_min_and_regresses_both_heads() {
    let mut cfg = Config::preset("tiny").unwrap();
    cfg.method.critic = CriticKind::TwinQ;
    let vs = nn::VarStore::new(Device::Cpu);
    let critic = Critic::new(&vs.root(), &cfg, 7, 2);
    let h = Tensor::randn([6, 7], (Kind::Float, Device::Cpu));
    let a = Tensor::rand([6, 2], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
    let y = Tensor::randn([6, 1], (Kind::Float, Device::Cpu));
    let Critic::TwinQ(twin) = &critic else {
        panic!("critic = twin-q built {critic:?}")
    };
    let (q1, q2) = twin.forward(&h, &a);
    let v = |t: &Tensor| Vec::<f64>::try_from(t.to_kind(Kind::Double).flatten(0, -1)).unwrap();
    let (q1, q2, y) = (v(&q1), v(&q2), v(&y));
    assert!(q1 != q2, "the two heads must be initialized apart");
    let min: Vec<f64> = q1.iter().zip(&q2).map(|(a, b)| a.min(*b)).collect();
    let close = |got: &[f64], want: &[f64]| got.iter().zip(want).all(|(g, w)| (g - w).abs() < 1e-6);
    assert!(
        close(&v(&critic.q(&h, &a)), &min),
        "the actor's Q is min(Q1, Q2)"
    );
    let (u, eps) = (
        Tensor::rand([6, 4], (Kind::Float, Device::Cpu)),
        Tensor::randn([6, 4], (Kind::Float, Device::Cpu)),
    );
    assert!(
        close(&v(&critic.target_values(&h, &a, &u, &eps)), &min),
        "one target, no sampling"
    );
    // mse(Q1, y) + mse(Q2, y), by hand.
    let mse = |q: &[f64]| q.iter().zip(&y).map(|(q, y)| (q - y).powi(2)).sum::<f64>() / 6.0;
    let (loss, mean_q) = critic.loss(
        &h,
        &a,
        &Tensor::from_slice(&y).view([6, 1]).to_kind(Kind::Float),
        Kind::Float,
    );
    assert!((loss.double_value(&[]) - (mse(&q1) + mse(&q2))).abs() < 1e-5);
    assert!((mean_q.double_value(&[]) - q1.iter().sum::<f64>() / 6.0).abs() < 1e-6);
    // single-q: the same first head alone, no min.
    cfg.method.critic = CriticKind::SingleQ;
    let vs1 = nn::VarStore::new(Device::Cpu);
    let single = Critic::new(&vs1.root(), &cfg, 7, 2);
    let mut copy = vs1;
    copy.copy(&vs).unwrap();
    assert!(
        close(&v(&single.q(&h, &a)), &q1),
        "single-q's Q is the first head"
    );
    let y_t = Tensor::from_slice(&y).view([6, 1]).to_kind(Kind::Float);
    let (loss1, _) = single.loss(&h, &a, &y_t, Kind::Float);
    assert!((loss1.double_value(&[]) - mse(&q1)).abs() < 1e-5);
}

#[test]
fn the_critic_std_metric_is_the_mean_of_the_mixture_std() {
    let mut cfg = Config::preset("tiny").unwrap();
    let vs = nn::VarStore::new(Device::Cpu);
    let h = Tensor::randn([5, 7], (Kind::Float, Device::Cpu));
    let a = Tensor::rand([5, 2], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
    let y = Tensor::randn([5, 4], (Kind::Float, Device::Cpu)) * 0.1;
    let critic = Critic::new(&vs.root(), &cfg, 7, 2);
    let Critic::Mog(mog) = &critic else {
        panic!("critic = mog built {critic:?}")
    };
    // sqrt(sum_k w_k (sigma_k^2 + mu_k^2) - mean^2) per transition, in float64 on the host.
    let z = mog.forward(&h, &a);
    let rows = |t: &Tensor| -> Vec<Vec<f64>> {
        let t = t.to_kind(Kind::Double);
        (0..5)
            .map(|i| Vec::<f64>::try_from(t.get(i)).unwrap())
            .collect()
    };
    let (w, mu, sigma) = (rows(&z.log_w.exp()), rows(&z.mu), rows(&z.sigma));
    let want = (0..5)
        .map(|i| {
            let mean: f64 = (0..3).map(|k| w[i][k] * mu[i][k]).sum();
            let second: f64 = (0..3)
                .map(|k| w[i][k] * (sigma[i][k].powi(2) + mu[i][k].powi(2)))
                .sum();
            (second - mean * mean).sqrt()
        })
        .sum::<f64>()
        / 5.0;
    let (loss, q, std) = critic.loss_with_std(&h, &a, &y, Kind::Float);
    let got = std.expect("the MoG has a std").double_value(&[]);
    assert!(
        (got - want).abs() < 1e-6 * want.max(1.0),
        "{got} against {want}"
    );
    let (l2, q2) = critic.loss(&h, &a, &y, Kind::Float);
    assert_eq!(loss.double_value(&[]), l2.double_value(&[]));
    assert_eq!(q.double_value(&[]), q2.double_value(&[]));
    cfg.method.critic = CriticKind::TwinQ;
    let twin = Critic::new(&nn::VarStore::new(Device::Cpu).root(), &cfg, 7, 2);
    let y1 = y.narrow(1, 0, 1);
    assert!(
        twin.loss_with_std(&h, &a, &y1, Kind::Float).2.is_none(),
        "no distribution, no std"
    );
}

#[test]
fn beta_nll_weights_each_transition_by_its_mixture_variance() {
    let mut cfg = Config::preset("tiny").unwrap();
    let vs = nn::VarStore::new(Device::Cpu);
    let h = Tensor::randn([5, 7], (Kind::Float, Device::Cpu));
    let a = Tensor::rand([5, 2], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
    let y = Tensor::randn([5, 4], (Kind::Float, Device::Cpu)) * 0.1;
    let mut critic = Critic::new(&vs.root(), &cfg, 7, 2);
    let Critic::Mog(mog) = &critic else {
        panic!("critic = mog built {critic:?}")
    };
    let z = mog.forward(&h, &a);
    let (lp, var) = (z.log_prob(&y), z.variance());
    let loss = |c: &Critic| c.loss(&h, &a, &y, Kind::Float).0.double_value(&[]);
    let want0 = -lp.mean(Kind::Float).double_value(&[]);
    assert!((loss(&critic) - want0).abs() < 1e-6, "beta 0 is eq. 9");
    if let Critic::Mog(m) = &mut critic {
        m.nll_beta = 0.5;
    }
    let want = -(lp * var.sqrt()).mean(Kind::Float).double_value(&[]);
    assert!(
        (loss(&critic) - want).abs() < 1e-6,
        "{} against {want}",
        loss(&critic)
    );
    assert!(
        (want - want0).abs() > 1e-3,
        "the weights must change the loss"
    );
    cfg.method.critic_nll_beta = 0.5;
    let vs2 = nn::VarStore::new(Device::Cpu);
    let Critic::Mog(m) = Critic::new(&vs2.root(), &cfg, 7, 2) else {
        unreachable!("critic = mog")
    };
    assert_eq!(m.nll_beta, 0.5, "critic_nll_beta reaches the critic");
    cfg.method.critic_nll_beta = 1.5;
    assert!(cfg.validate().is_err(), "beta above 1 is refused");
}

#[test]
fn random_shift_is_an_exact_crop_of_the_padded_image() {
    let (b, c, h, w) = (9i64, 2i64, 6i64, 7i64);
    let x = Tensor::arange(b * c * h * w, (Kind::Float, Device::Cpu)).view([b, c, h, w]);
    let shifts: Vec<i64> = (0..b).flat_map(|i| [i - 4, 4 - (i * 3) % 9]).collect();
    let st = Tensor::from_slice(&shifts).view([b, 2]);
    let y = random_shift(&x, &st);
    let pad = 4;
    let xp = x.pad([pad, pad, pad, pad], "replicate", None);
    for i in 0..b {
        let (dy, dx) = (shifts[2 * i as usize], shifts[2 * i as usize + 1]);
        let crop = xp.get(i).narrow(1, dy + pad, h).narrow(2, dx + pad, w);
        assert!(crop.equal(&y.get(i)), "sample {i} shift ({dy}, {dx})");
    }
}

#[test]
fn drawn_shifts_cover_minus_four_to_four() {
    let cfg = Config::preset("tiny").unwrap();
    let mut agent = Agent::new(&cfg, ObsSpec::pixels(9, 16, 16), 2, Device::Cpu, 1).unwrap();
    let mut seen = [[0usize; 9]; 2];
    for _ in 0..50 {
        let n = agent.draw_noise(32);
        for s in [n.shift_obs.unwrap(), n.shift_next.unwrap()] {
            let v = Vec::<i64>::try_from(s.flatten(0, -1)).unwrap();
            for (j, d) in v.iter().enumerate() {
                assert!((-4..=4).contains(d));
                seen[j % 2][(d + 4) as usize] += 1;
            }
        }
    }
    assert!(
        seen.iter().all(|axis| axis.iter().all(|&n| n > 0)),
        "{seen:?}"
    );
}

#[test]
fn dormant_ratio_by_hand() {
    // Layer of 4 neurons with E|h| = (1, 1, 2, 0.05): mean 1.0125, scores (0.99, 0.99, 1.98, 0.049).
    let a = t2(&[1.0, -1.0, 2.0, 0.05, -1.0, 1.0, -2.0, -0.05], 2, 4);
    assert_eq!(dormant_ratio(&[a.shallow_clone()], 0.025), 0.0);
    assert_eq!(dormant_ratio(&[a.shallow_clone()], 0.05), 0.25);
    // A second layer of 2 neurons with one dead: 2 dormant of 6 at tau 0.05.
    let l2 = t2(&[0.0, 3.0, 0.0, 1.0], 2, 2);
    assert!((dormant_ratio(&[a, l2], 0.05) - 2.0 / 6.0).abs() < 1e-12);
    assert_eq!(
        dormant_ratio(&[Tensor::zeros([3, 5], (Kind::Float, Device::Cpu))], 0.025),
        1.0
    );
}

#[test]
fn presets_round_trip_through_toml() {
    for name in ["dmc-medium", "dmc-hard", "metaworld", "tiny"] {
        let c = Config::preset(name).unwrap();
        assert_eq!(Config::from_toml(&c.to_toml()).unwrap(), c, "{name}");
    }
    let hard = Config::preset("dmc-hard").unwrap();
    assert_eq!((hard.method.lr, hard.method.feature_dim), (8e-5, 100));
    let med = Config::preset("dmc-medium").unwrap();
    assert_eq!(
        (
            med.method.lr,
            med.method.feature_dim,
            med.method.hidden_dim,
            med.method.batch_size
        ),
        (1e-4, 50, 1024, 256)
    );
    assert_eq!(
        (
            med.method.num_target_samples,
            med.method.num_mixtures,
            med.method.eta,
            med.method.ppe_alpha
        ),
        (20, 3, 0.05, 2.0)
    );
    assert!(Config::preset("nope").is_err());
    let partial = Config::from_toml("lr = 0.001\nproxy = \"uniform-action\"\n").unwrap();
    assert_eq!(partial.method.lr, 0.001);
    assert_eq!(partial.method.proxy, cp3er_agent::Proxy::UniformAction);
    assert!(Config::from_toml("bogus = 1\n").is_err());
}
