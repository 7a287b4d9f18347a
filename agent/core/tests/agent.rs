//! The update on a fixed batch, checkpoints (exact continuation, corruption refused), acting,
//! and skipped non-finite updates.
use cp3er_agent::{Agent, Batch, Config, ObsSpec, Proxy};
use tch::{Device, Kind, Tensor};

fn tiny() -> Config {
    let mut c = Config::preset("tiny").unwrap();
    c.method.dormant_every = 5;
    c
}

fn pixel_batch(b: i64, a: i64, reward: f64) -> Batch {
    // Torch's generator is process-wide: the lock keeps another test's agent init (on another
    // thread) from drawing between the seed and these draws.
    let _init = cp3er_agent::init_lock();
    tch::manual_seed(3);
    let shape = [b, 9, 20, 20];
    Batch {
        obs: Tensor::randint(256, shape, (Kind::Uint8, Device::Cpu)),
        next_obs: Tensor::randint(256, shape, (Kind::Uint8, Device::Cpu)),
        action: Tensor::rand([b, a], (Kind::Float, Device::Cpu)) * 2.0 - 1.0,
        reward: Tensor::full([b, 1], reward, (Kind::Float, Device::Cpu)),
        discount: Tensor::full([b, 1], 0.99, (Kind::Float, Device::Cpu)),
    }
}

fn weights(a: &Agent) -> Vec<(String, Tensor)> {
    a.named_weights()
        .into_iter()
        .map(|(n, t)| (n, t.copy()))
        .collect()
}

fn same(a: &[(String, Tensor)], b: &[(String, Tensor)]) -> bool {
    a.len() == b.len()
        && a.iter()
            .zip(b)
            .all(|((n1, t1), (n2, t2))| n1 == n2 && t1.equal(t2))
}

#[test]
fn critic_loss_falls_and_actor_q_rises_on_a_fixed_batch() {
    // A larger step than the paper's 1e-4 so that 60 updates show the trend.
    let cfg = {
        let mut c = tiny();
        c.method.lr = 1e-3;
        c
    };
    let mut agent = Agent::new(&cfg, ObsSpec::pixels(9, 20, 20), 2, Device::Cpu, 0).unwrap();
    let batch = pixel_batch(cfg.method.batch_size as i64, 2, 1.0);
    let first = agent.update(&batch);
    let mut last = first.clone();
    for _ in 0..60 {
        last = agent.update(&batch);
    }
    println!("first {first:?}\nlast {last:?}");
    assert!(
        last.critic_loss < 0.5 * first.critic_loss,
        "critic loss {} -> {}",
        first.critic_loss,
        last.critic_loss
    );
    assert!(
        last.actor_q > first.actor_q + 0.01,
        "actor Q {} -> {}",
        first.actor_q,
        last.actor_q
    );
    assert!(last.consistency_loss.is_finite() && last.consistency_loss >= 0.0);
    assert!(
        last.critic_std.is_finite() && last.critic_std > 0.0,
        "{}",
        last.critic_std
    );
    assert!(!last.critic_skipped && !last.actor_skipped);
    assert_eq!(last.update, 61);
    assert_eq!(agent.num_updates(), 61);
}

#[test]
fn dormant_ratio_is_reported_every_n_updates() {
    let cfg = tiny();
    let mut agent = Agent::new(&cfg, ObsSpec::state(4), 2, Device::Cpu, 0).unwrap();
    let b = cfg.method.batch_size as i64;
    let batch = Batch {
        obs: Tensor::randn([b, 4], (Kind::Float, Device::Cpu)),
        next_obs: Tensor::randn([b, 4], (Kind::Float, Device::Cpu)),
        action: Tensor::zeros([b, 2], (Kind::Float, Device::Cpu)),
        reward: Tensor::ones([b, 1], (Kind::Float, Device::Cpu)),
        discount: Tensor::ones([b, 1], (Kind::Float, Device::Cpu)),
    };
    for i in 1..=10 {
        let m = agent.update(&batch);
        assert_eq!(m.dormant_ratio.is_some(), i % 5 == 0, "update {i}");
        if let Some(r) = m.dormant_ratio {
            assert!((0.0..=1.0).contains(&r));
        }
    }
}

#[test]
fn save_load_then_update_equals_update() {
    let cfg = tiny();
    let spec = ObsSpec::pixels(9, 20, 20);
    let mut a = Agent::new(&cfg, spec, 2, Device::Cpu, 42).unwrap();
    let batch = pixel_batch(cfg.method.batch_size as i64, 2, 0.5);
    for _ in 0..3 {
        a.update(&batch);
    }
    let dir = std::env::temp_dir().join(format!("cp3er-ckpt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("agent.safetensors");
    let extra = serde_json::json!({"frames": 1234, "episodes": 7});
    a.save(&path, &extra).unwrap();
    let (mut b, extra_back) = Agent::load(&path, Device::Cpu).unwrap();
    assert_eq!(extra_back, extra);
    assert_eq!(b.num_updates(), 3);
    assert_eq!(b.config(), a.config());
    assert!(same(&weights(&a), &weights(&b)), "weights after load");
    let ma = a.update(&batch);
    let mb = b.update(&batch);
    assert_eq!(ma, mb);
    assert!(
        same(&weights(&a), &weights(&b)),
        "weights after one more update"
    );
    // The RNG continues too: the next actions agree.
    let obs = Tensor::randint(256, [2, 9, 20, 20], (Kind::Uint8, Device::Cpu));
    assert!(a.act(&obs, false).equal(&b.act(&obs, false)));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn corrupt_or_truncated_checkpoints_are_refused() {
    let cfg = tiny();
    let a = Agent::new(&cfg, ObsSpec::state(3), 2, Device::Cpu, 1).unwrap();
    let dir = std::env::temp_dir().join(format!("cp3er-corrupt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("a.safetensors");
    a.save(&path, &serde_json::Value::Null).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    // No temp file is left behind.
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);

    let mut flipped = bytes.clone();
    let n = flipped.len();
    flipped[n - 10] ^= 0x40;
    std::fs::write(&path, &flipped).unwrap();
    let e = Agent::load(&path, Device::Cpu)
        .err()
        .expect("a flipped byte is refused");
    assert!(e.to_string().contains("checksum"), "{e}");

    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let e = Agent::load(&path, Device::Cpu)
        .err()
        .expect("a truncated file is refused");
    assert!(e.to_string().contains("truncated"), "{e}");

    assert!(Agent::load(dir.join("missing"), Device::Cpu).is_err());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn non_finite_losses_skip_the_step() {
    let cfg = tiny();
    let mut agent = Agent::new(&cfg, ObsSpec::pixels(9, 20, 20), 2, Device::Cpu, 0).unwrap();
    let before = weights(&agent);
    let batch = pixel_batch(cfg.method.batch_size as i64, 2, f64::NAN);
    let m = agent.update(&batch);
    assert!(m.critic_skipped, "{m:?}");
    assert_eq!(agent.num_skipped(), 1);
    assert_eq!(m.skipped_in_a_row, 1);
    let after = weights(&agent);
    for ((n, t0), (_, t1)) in before.iter().zip(&after) {
        if n.starts_with("encoder.") || n.starts_with("critic.") {
            assert!(t0.equal(t1), "{n} changed on a skipped step");
        }
        assert!(
            bool::try_from(t1.isfinite().all()).unwrap(),
            "{n} not finite"
        );
    }
}

#[test]
fn act_gives_actions_in_the_box_for_pixels_and_states() {
    let cfg = {
        let mut c = tiny();
        c.method.proxy = Proxy::UniformReplay;
        c
    };
    let mut p = Agent::new(&cfg, ObsSpec::pixels(9, 20, 20), 6, Device::Cpu, 0).unwrap();
    let obs = Tensor::randint(256, [3, 9, 20, 20], (Kind::Uint8, Device::Cpu));
    let a = p.act(&obs, true);
    assert_eq!(a.size(), vec![3, 6]);
    assert_eq!(a.kind(), Kind::Float);
    assert!(a.abs().max().double_value(&[]) <= 1.0);
    // Stochastic: two calls differ.
    assert!(!a.equal(&p.act(&obs, true)));
    let mut s = Agent::new(&cfg, ObsSpec::state(5), 1, Device::Cpu, 0).unwrap();
    let a = s.act(&Tensor::randn([4, 5], (Kind::Float, Device::Cpu)), false);
    assert_eq!(a.size(), vec![4, 1]);
    assert!(Agent::new(
        &cfg,
        ObsSpec {
            pixels: None,
            state_dim: None
        },
        2,
        Device::Cpu,
        0
    )
    .is_err());
    assert!(Agent::new(&cfg, ObsSpec::state(3), 0, Device::Cpu, 0).is_err());
}

#[test]
fn encoder_size_follows_the_observation_shape() {
    assert_eq!(cp3er_agent::encoder::output_side(84), 35);
    assert_eq!(32 * 35 * 35, 39200);
    assert_eq!(cp3er_agent::encoder::output_side(20), 3);
}
