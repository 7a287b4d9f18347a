//! `precision = bf16`: the encoder and the trunks in bfloat16 where the CPU has it (the losses
//! then differ from fp32's by bfloat16's rounding, not more), fp32 where it does not.
use cp3er_agent::encoder::native_bf16;
use cp3er_agent::{Agent, Batch, Config, ObsSpec, Precision};
use tch::{Device, Kind, Tensor};

fn cfg(precision: Precision) -> Config {
    let mut c = Config::preset("tiny").unwrap();
    c.method.precision = precision;
    c.method.lr = 1e-3;
    c
}

fn batch(b: i64) -> Batch {
    // Torch's generator is process-wide: the lock keeps another test's agent init (on another
    // thread) from drawing between the seed and these draws.
    let _init = cp3er_agent::init_lock();
    tch::manual_seed(5);
    let shape = [b, 9, 24, 24];
    Batch {
        obs: Tensor::randint(256, shape, (Kind::Uint8, Device::Cpu)),
        next_obs: Tensor::randint(256, shape, (Kind::Uint8, Device::Cpu)),
        action: Tensor::rand([b, 2], (Kind::Float, Device::Cpu)) * 2.0 - 1.0,
        reward: Tensor::ones([b, 1], (Kind::Float, Device::Cpu)),
        discount: Tensor::full([b, 1], 0.99, (Kind::Float, Device::Cpu)),
    }
}

fn agent(p: Precision) -> Agent {
    Agent::new(&cfg(p), ObsSpec::pixels(9, 24, 24), 2, Device::Cpu, 7).unwrap()
}

#[test]
fn bf16_losses_are_fp32_losses_to_bf16s_rounding_or_fp32_where_the_cpu_has_none() {
    let (mut fp32, bf16) = (agent(Precision::Fp32), agent(Precision::Bf16));
    let b = batch(cfg(Precision::Fp32).method.batch_size as i64);
    let noise = fp32.draw_noise(b.action.size()[0] as usize);
    let (l32, l16) = (fp32.losses(&b, &noise), bf16.losses(&b, &noise));
    let pairs = [
        ("critic", l32.critic, l16.critic),
        ("mean_q", l32.mean_q, l16.mean_q),
        ("actor_q", l32.actor_q, l16.actor_q),
    ];
    if !native_bf16(Device::Cpu) {
        eprintln!("no avx512_bf16 or amx_bf16 on this CPU: bf16 runs fp32");
        assert_eq!(l32, l16, "where the CPU has no bf16 the agent runs fp32");
        return;
    }
    let mut differ = false;
    for (name, a, c) in pairs {
        // bf16 keeps 8 bits of mantissa: 2^-8 relative per rounding, a few percent through the
        // encoder's four convolutions and the trunk, on values of order one.
        let tol = 0.05 * a.abs().max(0.1);
        assert!((a - c).abs() < tol, "{name}: fp32 {a}, bf16 {c}");
        differ |= a != c;
    }
    assert!(
        differ,
        "bf16 gave fp32's losses to the last bit: it did not run in bf16"
    );
}

#[test]
fn a_bf16_agent_learns_a_fixed_batch_as_fp32_does() {
    let mut a = agent(Precision::Bf16);
    let b = batch(cfg(Precision::Bf16).method.batch_size as i64);
    let first = a.update(&b);
    let mut last = first.clone();
    for _ in 0..60 {
        last = a.update(&b);
    }
    assert!(!last.critic_skipped && !last.actor_skipped, "{last:?}");
    assert!(
        last.critic_loss < 0.5 * first.critic_loss,
        "critic loss {} -> {}",
        first.critic_loss,
        last.critic_loss
    );
    // The weights stay float32 (master weights) whatever the precision.
    assert!(a
        .named_weights()
        .iter()
        .all(|(_, t)| t.kind() == Kind::Float));
}

#[test]
fn precision_is_a_config_field_with_two_values() {
    let c = Config::from_toml("precision = \"bf16\"").unwrap();
    assert_eq!(c.method.precision, Precision::Bf16);
    assert_eq!(Config::default().method.precision, Precision::Fp32);
    let e = Config::from_toml("precision = \"fp16\"")
        .unwrap_err()
        .to_string();
    assert!(e.contains("fp16") && e.contains("bf16"), "{e}");
    assert_eq!("bf16".parse::<Precision>(), Ok(Precision::Bf16));
    assert!("half"
        .parse::<Precision>()
        .unwrap_err()
        .contains("fp32 or bf16"));
}
