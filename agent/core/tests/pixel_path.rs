//! Invariants of the pixel path that a silent bug would break, for CP3ER and DrQ-v2: the encoder
//! trains on the critic's gradient only, obs and next_obs get independent shifts, the critic
//! fits a fixed pixel batch, and the replay rebuilds exactly the stacks it was given.
use cp3er_agent::{
    noise, Agent, Batch, Config, DrqV2, ObsRef, ObsSpec, Replay, Sampler, Transition, UpdateMetrics,
};
use tch::{Device, Kind, Tensor};

fn tiny() -> Config {
    let mut c = Config::preset("tiny").unwrap();
    c.method.batch_size = 16;
    c
}

/// A random pixel batch from a seeded ChaCha stream (not torch's global generator, which tests
/// running in parallel reseed).
fn pixel_batch(b: i64, a: i64) -> Batch {
    let mut rng = noise::rng_from_seed(5);
    let n = (b * 9 * 20 * 20) as usize;
    let px = |rng: &mut noise::AgentRng| {
        let v: Vec<u8> = noise::ints(rng, n, 0, 255)
            .into_iter()
            .map(|x| x as u8)
            .collect();
        Tensor::from_slice(&v).view([b, 9, 20, 20])
    };
    let u = |rng: &mut noise::AgentRng, k: i64, lo: f32| {
        Tensor::from_slice(&noise::uniforms(rng, (b * k) as usize, lo, 1.0)).view([b, k])
    };
    Batch {
        obs: px(&mut rng),
        next_obs: px(&mut rng),
        action: u(&mut rng, a, -1.0),
        reward: u(&mut rng, 1, 0.0),
        discount: Tensor::full([b, 1], 0.99, (Kind::Float, Device::Cpu)),
    }
}

/// Standard normals shaped like `t`, from a seeded stream.
fn normals_like(t: &Tensor, seed: u64, scale: f64) -> Tensor {
    let mut rng = noise::rng_from_seed(seed);
    let v = noise::normals(&mut rng, t.numel());
    Tensor::from_slice(&v).view(t.size().as_slice()) * scale
}

/// Copies of the weights whose names start with `prefix`.
fn group(w: Vec<(String, Tensor)>, prefix: &str) -> Vec<Tensor> {
    w.into_iter()
        .filter(|(n, _)| n.starts_with(prefix))
        .map(|(_, t)| t.copy())
        .collect()
}

/// Equal up to float reduction order (1e-8; an Adam step of a leaked gradient is ~lr = 1e-4).
fn equal(a: &[Tensor], b: &[Tensor]) -> bool {
    a.len() == b.len()
        && a.iter()
            .zip(b)
            .all(|(x, y)| x.allclose(y, 0.0, 1e-8, false))
}

#[test]
fn cp3er_encoder_moves_with_the_critic_and_not_with_the_actor() {
    let cfg = tiny();
    let spec = ObsSpec::pixels(9, 20, 20);
    let batch = pixel_batch(16, 2);
    let run = |change: &dyn Fn(&mut cp3er_agent::agent::UpdateNoise)| {
        let mut agent = Agent::new(&cfg, spec, 2, Device::Cpu, 3).unwrap();
        let before = group(agent.named_weights(), "encoder.");
        let mut noise = agent.draw_noise(16);
        change(&mut noise);
        agent.update_with_noise(&batch, &noise);
        (
            before,
            group(agent.named_weights(), "encoder."),
            group(agent.named_weights(), "actor."),
        )
    };
    let (before, enc, actor) = run(&|_| {});
    assert!(
        !equal(&before, &enc),
        "the encoder did not move in an update"
    );
    let (_, enc0, actor0) = run(&|_| {});
    assert!(
        equal(&enc, &enc0) && equal(&actor, &actor0),
        "the update is not deterministic"
    );
    // Other actor noise (the actor's sample, L_c's levels and noise): a different actor step,
    // the very same encoder step.
    let (_, enc_a, actor_a) = run(&|n| {
        n.actor_z = normals_like(&n.actor_z, 1, 1.0);
        n.consistency_z = normals_like(&n.consistency_z, 2, 1.0);
        n.k = n.k.iter().map(|k| (k + 7) % 39).collect();
    });
    assert!(!equal(&actor, &actor_a), "the actor noise changed nothing");
    assert!(
        equal(&enc, &enc_a),
        "the actor's loss reached the encoder (its input must be detached)"
    );
    // Other critic noise (the target samples): a different encoder step.
    let (_, enc_c, _) = run(&|n| n.target_eps = normals_like(&n.target_eps, 3, 1.0));
    assert!(
        !equal(&enc, &enc_c),
        "the critic's loss did not reach the encoder"
    );
}

#[test]
fn drqv2_encoder_moves_with_the_critic_and_not_with_the_actor() {
    let cfg = tiny();
    let spec = ObsSpec::pixels(9, 20, 20);
    let batch = pixel_batch(16, 2);
    let run = |change: &dyn Fn(&mut cp3er_agent::drqv2::DrqNoise)| {
        let mut agent = DrqV2::new(&cfg, spec, 2, Device::Cpu, 3).unwrap();
        let before = group(agent.named_weights(), "encoder.");
        let mut noise = agent.draw_noise(16);
        change(&mut noise);
        agent.update_with_noise(&batch, &noise);
        (
            before,
            group(agent.named_weights(), "encoder."),
            group(agent.named_weights(), "actor."),
        )
    };
    let (before, enc, actor) = run(&|_| {});
    assert!(!equal(&before, &enc));
    let (_, enc_a, actor_a) = run(&|n| n.actor_z = normals_like(&n.actor_z, 4, 3.0));
    assert!(!equal(&actor, &actor_a), "the actor noise changed nothing");
    assert!(equal(&enc, &enc_a), "the actor's loss reached the encoder");
    let (_, enc_c, _) = run(&|n| n.next_z = normals_like(&n.next_z, 5, 3.0));
    assert!(
        !equal(&enc, &enc_c),
        "the critic's loss did not reach the encoder"
    );
}

/// Shifts of obs and next_obs: each in [-4, 4], and drawn independently (the two shifts of a
/// sample agree on an axis about 1/9 of the time, as independent uniforms on 9 values do).
fn check_independent(pairs: &[(i64, i64)]) {
    let n = pairs.len() as f64;
    let same = pairs.iter().filter(|(a, b)| a == b).count() as f64 / n;
    assert!(
        (same - 1.0 / 9.0).abs() < 0.03,
        "obs and next_obs shifts agree {same:.3} of the time (independent: 0.111)"
    );
    let mean = |f: &dyn Fn(&(i64, i64)) -> f64| pairs.iter().map(f).sum::<f64>() / n;
    let (ma, mb) = (mean(&|p| p.0 as f64), mean(&|p| p.1 as f64));
    let cov = mean(&|p| (p.0 as f64 - ma) * (p.1 as f64 - mb));
    // Var of U{-4..4} is 20/3; the correlation of independent draws is 0 +- ~0.03 here.
    assert!(
        (cov / (20.0 / 3.0)).abs() < 0.05,
        "correlation {}",
        cov / (20.0 / 3.0)
    );
}

fn pairs(obs: &Tensor, next: &Tensor, out: &mut Vec<(i64, i64)>) {
    let a = Vec::<i64>::try_from(obs.flatten(0, -1)).unwrap();
    let b = Vec::<i64>::try_from(next.flatten(0, -1)).unwrap();
    assert!(a.iter().chain(&b).all(|d| (-4..=4).contains(d)));
    out.extend(a.into_iter().zip(b));
}

#[test]
fn obs_and_next_obs_get_independent_shifts() {
    let cfg = tiny();
    let spec = ObsSpec::pixels(9, 16, 16);
    let mut cp = Agent::new(&cfg, spec, 2, Device::Cpu, 1).unwrap();
    let mut drq = DrqV2::new(&cfg, spec, 2, Device::Cpu, 1).unwrap();
    let (mut p1, mut p2) = (Vec::new(), Vec::new());
    for _ in 0..40 {
        let n = cp.draw_noise(64);
        pairs(
            n.shift_obs.as_ref().unwrap(),
            n.shift_next.as_ref().unwrap(),
            &mut p1,
        );
        let n = drq.draw_noise(64);
        pairs(
            n.shift_obs.as_ref().unwrap(),
            n.shift_next.as_ref().unwrap(),
            &mut p2,
        );
    }
    check_independent(&p1);
    check_independent(&p2);
}

/// 61 updates on one pixel batch: the critic loss at least halves and the actor's Q rises;
/// returns the last update's metrics.
fn fits_a_fixed_batch(mut update: impl FnMut(&Batch) -> UpdateMetrics) -> UpdateMetrics {
    let batch = pixel_batch(16, 2);
    let first = update(&batch);
    let mut last = first.clone();
    for _ in 0..60 {
        last = update(&batch);
    }
    assert!(
        last.critic_loss < 0.5 * first.critic_loss,
        "critic loss {} -> {}",
        first.critic_loss,
        last.critic_loss
    );
    assert!(
        last.actor_q > first.actor_q,
        "{} -> {}",
        first.actor_q,
        last.actor_q
    );
    last
}

#[test]
fn drqv2_critic_loss_falls_and_actor_q_rises_on_a_fixed_batch() {
    let cfg = {
        let mut c = tiny();
        c.method.lr = 1e-3;
        c
    };
    let mut agent = DrqV2::new(&cfg, ObsSpec::pixels(9, 20, 20), 2, Device::Cpu, 0).unwrap();
    let last = fits_a_fixed_batch(|b| agent.update(b));
    assert!(last.consistency_loss.is_nan(), "DrQ-v2 has no L_c");
    assert_eq!(agent.num_updates(), 61);
}

#[test]
fn cp3er_with_the_twin_q_critic_learns_a_fixed_batch_and_names_its_heads() {
    let cfg = {
        let mut c = tiny();
        c.method.lr = 1e-3;
        c.method.critic = cp3er_agent::CriticKind::TwinQ;
        c
    };
    let mut agent = Agent::new(&cfg, ObsSpec::pixels(9, 20, 20), 2, Device::Cpu, 0).unwrap();
    let names: Vec<String> = agent.named_weights().into_iter().map(|(n, _)| n).collect();
    for head in ["critic.q1.", "critic.q2.", "critic_target.q1."] {
        assert!(
            names.iter().any(|n| n.starts_with(head)),
            "no {head}* in {names:?}"
        );
    }
    assert!(
        !names.iter().any(|n| n.starts_with("critic.mu")),
        "a MoG head in {names:?}"
    );
    let last = fits_a_fixed_batch(|b| agent.update(b));
    assert!(
        last.consistency_loss.is_finite(),
        "L_c stays on with the twin critic"
    );
}

#[test]
fn drqv2_noise_follows_its_schedule_and_eval_is_the_mean() {
    let cfg = {
        let mut c = tiny();
        c.drqv2.stddev_schedule = "linear(1.0,0.1,1000)".into();
        c
    };
    let mut agent = DrqV2::new(&cfg, ObsSpec::state(3), 2, Device::Cpu, 0).unwrap();
    for (step, want) in [(0u64, 1.0), (500, 0.55), (1000, 0.1), (5000, 0.1)] {
        agent.set_step(step);
        assert!((agent.stddev() - want).abs() < 1e-12, "step {step}");
    }
    let obs = Tensor::ones([4, 3], (Kind::Float, Device::Cpu));
    let e1 = agent.act(&obs, true);
    let e2 = agent.act(&obs, true);
    assert!(
        e1.equal(&e2),
        "evaluation actions are the deterministic mean"
    );
    agent.set_step(0);
    let t = agent.act(&obs, false);
    assert!(
        !t.equal(&e1),
        "training actions carry the exploration noise"
    );
    let (lo, hi) = (t.min().double_value(&[]), t.max().double_value(&[]));
    assert!(lo >= -1.0 && hi <= 1.0, "actions leave the box: {lo} {hi}");
}

#[test]
fn replay_rebuilds_the_stacks_it_was_given_oldest_frame_first() {
    // Frames whose bytes name (episode, step): a stack is [f(t-2), f(t-1), f(t)], the first
    // frame repeated at an episode start, exactly as the server sends them.
    let (h, w, a) = (4usize, 4usize, 1usize);
    let frame = |ep: u8, t: u8| vec![ep * 50 + t; 3 * h * w];
    let stack = |ep: u8, t: u8| {
        let mut s = Vec::new();
        for d in [2u8, 1, 0] {
            s.extend(frame(ep, t.saturating_sub(d)));
        }
        s
    };
    let spec = ObsSpec::pixels(9, h, w);
    let mut r = Replay::new(1000, spec, 3, a, 1, 0.99, Sampler::Uniform).unwrap();
    let mut served = Vec::new();
    for ep in 0..3u8 {
        let first = stack(ep, 0);
        r.start_episode(
            0,
            ObsRef {
                pixels: Some(&first),
                state: None,
            },
        )
        .unwrap();
        for t in 0..10u8 {
            let next = stack(ep, t + 1);
            let act = [(ep as f32) * 0.1 + (t as f32) * 0.01];
            r.push(
                0,
                Transition {
                    action: &act,
                    reward: 0.0,
                    discount: 1.0,
                    next_obs: ObsRef {
                        pixels: Some(&next),
                        state: None,
                    },
                    terminated: false,
                    truncated: t == 9,
                },
            )
            .unwrap();
            served.push((act[0], stack(ep, t), next));
        }
    }
    let mut rng = cp3er_agent::noise::rng_from_seed(0);
    let b = r.sample(64, &mut rng).unwrap();
    let acts = Vec::<f32>::try_from(b.action.flatten(0, -1)).unwrap();
    let per = 9 * h * w;
    let obs = Vec::<u8>::try_from(b.obs.flatten(0, -1)).unwrap();
    let next = Vec::<u8>::try_from(b.next_obs.flatten(0, -1)).unwrap();
    for (i, act) in acts.iter().enumerate() {
        let (_, o, n) = served
            .iter()
            .find(|(x, _, _)| x == act)
            .expect("a sampled action that was never stored");
        assert_eq!(&obs[i * per..(i + 1) * per], &o[..], "obs of sample {i}");
        assert_eq!(
            &next[i * per..(i + 1) * per],
            &n[..],
            "next_obs of sample {i}"
        );
    }
}

#[test]
fn a_saturated_action_passes_gradient_only_with_the_straight_through_clamp() {
    use cp3er_agent::consistency::ConsistencyPolicy;
    use cp3er_agent::DenoiserClamp;
    let mut grads = Vec::new();
    let mut outs = Vec::new();
    for clamp in [DenoiserClamp::Hard, DenoiserClamp::StraightThrough] {
        let cfg = {
            let mut c = tiny();
            c.method.denoiser_clamp = clamp;
            c.method.actor_input = cp3er_agent::ActorInput::Raw;
            c
        };
        let vs = tch::nn::VarStore::new(Device::Cpu);
        // Weight init draws from torch's global generator: not while another test seeds it.
        let policy = {
            let _init = cp3er_agent::init_lock();
            ConsistencyPolicy::new(&vs.root(), &cfg, 3, 2)
        };
        let vars = vs.variables();
        let bias = &vars["out.bias"];
        // Push F's output far beyond the box: D = c_out F + c_skip x saturates at +1.
        let _ = tch::no_grad(|| bias.shallow_clone().fill_(50.0));
        let cond = Tensor::zeros([4, 3], (Kind::Float, Device::Cpu));
        let z = Tensor::zeros([4, 2], (Kind::Float, Device::Cpu));
        let a = policy.sample(&cond, &z);
        let g = Tensor::run_backward(&[&a.sum(Kind::Float)], &[bias], false, false);
        outs.push(a.detach());
        grads.push(g[0].abs().sum(Kind::Float).double_value(&[]));
    }
    assert!(outs[0].equal(&outs[1]), "the forward clamp differs");
    assert!(
        outs[0].eq(1.0).all().int64_value(&[]) == 1,
        "not saturated: {:?}",
        outs[0]
    );
    assert_eq!(grads[0], 0.0, "the hard clamp passed gradient at the bound");
    assert!(
        grads[1] > 1.0,
        "the straight-through clamp passed none: {}",
        grads[1]
    );
}
