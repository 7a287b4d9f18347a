//! The Rust losses and one update against an independent PyTorch reference
//! (tests/reference/reference.py, written from the spec), for the same weights and noise, in
//! float64. Losses agree within 1e-5 relative; weights after the update within 1e-8.
use cp3er_agent::checkpoint::write_file;
use cp3er_agent::{ActorInput, Agent, Batch, Config, ConsistencyTarget, ObsSpec, Proxy};
use std::collections::BTreeMap;
use std::path::PathBuf;
use tch::{Device, Kind, Tensor};

fn python() -> PathBuf {
    if let Ok(p) = std::env::var("CP3ER_PYTHON") {
        return p.into();
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/python")
}

fn scalar(st: &safetensors::SafeTensors, name: &str) -> f64 {
    values(st, name)[0]
}

fn values(st: &safetensors::SafeTensors, name: &str) -> Vec<f64> {
    let v = st
        .tensor(name)
        .unwrap_or_else(|_| panic!("{name} missing from the reference output"));
    v.data()
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

fn run_case(tag: &str, cfg: Config, spec: ObsSpec, action_dim: usize) {
    let mut agent = Agent::new(&cfg, spec, action_dim, Device::Cpu, 7).unwrap();
    agent.set_kind(Kind::Double);
    tch::manual_seed(11);
    let b = cfg.batch_size as i64;
    let a = action_dim as i64;
    let (obs, next_obs) = match spec.pixels {
        Some((c, h, w)) => {
            let shape = [b, c as i64, h as i64, w as i64];
            (
                Tensor::randint(256, shape, (Kind::Uint8, Device::Cpu)),
                Tensor::randint(256, shape, (Kind::Uint8, Device::Cpu)),
            )
        }
        None => {
            let d = spec.state_dim.unwrap() as i64;
            (
                Tensor::randn([b, d], (Kind::Float, Device::Cpu)),
                Tensor::randn([b, d], (Kind::Float, Device::Cpu)),
            )
        }
    };
    let batch = Batch {
        obs,
        next_obs,
        action: Tensor::rand([b, a], (Kind::Float, Device::Cpu)) * 2.0 - 1.0,
        reward: Tensor::rand([b, 1], (Kind::Float, Device::Cpu)),
        discount: Tensor::rand([b, 1], (Kind::Float, Device::Cpu)),
    };
    let noise = agent.draw_noise(cfg.batch_size);

    let mut tensors: Vec<(String, Tensor)> = agent.named_weights();
    let f64t = |t: &Tensor| t.to_kind(Kind::Double);
    let obs_t = |t: &Tensor| {
        if spec.pixels.is_some() {
            t.shallow_clone()
        } else {
            f64t(t)
        }
    };
    tensors.push(("batch.obs".into(), obs_t(&batch.obs)));
    tensors.push(("batch.next_obs".into(), obs_t(&batch.next_obs)));
    tensors.push(("batch.action".into(), f64t(&batch.action)));
    tensors.push(("batch.reward".into(), f64t(&batch.reward)));
    tensors.push(("batch.discount".into(), f64t(&batch.discount)));
    if let (Some(s), Some(n)) = (&noise.shift_obs, &noise.shift_next) {
        tensors.push(("noise.shift_obs".into(), s.shallow_clone()));
        tensors.push(("noise.shift_next".into(), n.shallow_clone()));
    }
    tensors.push(("noise.next_action_z".into(), f64t(&noise.next_action_z)));
    tensors.push(("noise.target_u".into(), f64t(&noise.target_u)));
    tensors.push(("noise.target_eps".into(), f64t(&noise.target_eps)));
    tensors.push(("noise.actor_z".into(), f64t(&noise.actor_z)));
    tensors.push(("noise.consistency_z".into(), f64t(&noise.consistency_z)));
    tensors.push(("noise.k".into(), Tensor::from_slice(&noise.k)));
    if let Some(p) = &noise.proxy_action {
        tensors.push(("noise.proxy_action".into(), f64t(p)));
    }
    let settings = serde_json::json!({
        "pixels": spec.pixels.is_some(),
        "actor_input": match cfg.actor_input { ActorInput::Trunk => "trunk", ActorInput::Raw => "raw" },
        "consistency_target": match cfg.consistency_target { ConsistencyTarget::Ema => "ema", ConsistencyTarget::Online => "online" },
        "proxy": match cfg.proxy { Proxy::Ppe => "ppe", Proxy::UniformReplay => "uniform-replay", Proxy::UniformAction => "uniform-action", Proxy::None => "none" },
        "sigma_min": cfg.sigma_min, "sigma_max": cfg.sigma_max, "sigma_data": cfg.sigma_data,
        "rho": cfg.rho, "num_noise_levels": cfg.num_noise_levels, "time_embed_dim": cfg.time_embed_dim,
        "critic_init_scale": cfg.critic_init_scale, "eta": cfg.eta, "tau": cfg.tau,
        "lr": cfg.lr, "beta1": cfg.adam_beta1, "beta2": cfg.adam_beta2, "eps": cfg.adam_eps,
    });
    let dir = std::env::temp_dir().join(format!("cp3er-ref-{}-{tag}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let input = dir.join("in.safetensors");
    let output = dir.join("out.safetensors");
    let mut meta = BTreeMap::new();
    meta.insert("settings".to_string(), settings.to_string());
    write_file(&input, &tensors, meta).unwrap();

    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/reference/reference.py");
    let out = std::process::Command::new(python())
        .arg(&script)
        .arg(&input)
        .arg(&output)
        .output()
        .expect("running the venv's python (set CP3ER_PYTHON to override)");
    assert!(
        out.status.success(),
        "reference.py failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let losses = agent.losses(&batch, &noise);
    agent.update_with_noise(&batch, &noise);
    let bytes = std::fs::read(&output).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let close = |name: &str, rust: f64| {
        let py = scalar(&st, name);
        let rel = (rust - py).abs() / py.abs().max(1e-12);
        println!("{tag} {name}: rust {rust:.12e} torch {py:.12e} rel {rel:.2e}");
        assert!(
            rel <= 1e-5,
            "{tag} {name}: rust {rust} vs torch {py} (rel {rel})"
        );
    };
    close("loss.critic", losses.critic);
    close("loss.mean_q", losses.mean_q);
    close("loss.consistency", losses.consistency);
    close("loss.actor", losses.actor);
    close("loss.actor_q", losses.actor_q);
    let mut worst = 0f64;
    for (name, t) in agent.named_weights() {
        let rust = Vec::<f64>::try_from(t.flatten(0, -1)).unwrap();
        let py = values(&st, &format!("after.{name}"));
        assert_eq!(rust.len(), py.len(), "{name}");
        for (r, p) in rust.iter().zip(&py) {
            worst = worst.max((r - p).abs());
            assert!(
                (r - p).abs() <= 1e-8,
                "{tag} {name} after one update: rust {r} vs torch {p}"
            );
        }
    }
    println!("{tag}: worst weight difference after one update {worst:.2e}");
    let _ = std::fs::remove_dir_all(&dir);
}

fn tiny() -> Config {
    Config {
        batch_size: 6,
        ..Config::preset("tiny").unwrap()
    }
}

#[test]
fn reference_pixels_trunk_ema_ppe() {
    run_case("trunk-ema-ppe", tiny(), ObsSpec::pixels(9, 20, 20), 3);
}

#[test]
fn reference_pixels_raw_online_uniform_action() {
    let cfg = Config {
        actor_input: ActorInput::Raw,
        consistency_target: ConsistencyTarget::Online,
        proxy: Proxy::UniformAction,
        ..tiny()
    };
    run_case(
        "raw-online-uniform-action",
        cfg,
        ObsSpec::pixels(9, 20, 20),
        2,
    );
}

#[test]
fn reference_state_consistency_ac() {
    let cfg = Config {
        proxy: Proxy::None,
        ..tiny()
    };
    run_case("state-none", cfg, ObsSpec::state(5), 2);
}
