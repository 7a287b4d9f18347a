//! The Rust losses, gradients and three updates against an independent PyTorch reference
//! (tests/reference/reference.py, written from the spec), for the same weights and noise, in
//! float64. Losses agree within 1e-5 relative; every gradient of every update within 1e-6 of
//! its tensor's largest magnitude; weights after the three updates within 1e-8.
//!
//! Adam's first steps are about plus or minus the learning rate whatever the gradient's size
//! (its update is invariant to scaling the loss), so the weights alone cannot see a loss that is
//! off by a constant factor: the gradients can, and each case checks that a doubled loss (its
//! gradients doubled) fails the gradient comparison.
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

/// Updates compared per case.
const UPDATES: usize = 3;

/// Compares the gradients of update `u` with the reference's: every element within 1e-6 of the
/// largest magnitude of its tensor (1e-12 absolute for an all-zero tensor). Returns the worst
/// difference relative to that scale, or which tensor failed.
fn compare_gradients(
    st: &safetensors::SafeTensors,
    u: usize,
    grads: &[(String, Tensor)],
) -> Result<f64, String> {
    let mut worst = 0f64;
    for (name, g) in grads {
        let rust = Vec::<f64>::try_from(g.to_kind(Kind::Double).flatten(0, -1)).unwrap();
        let py = values(st, &format!("grad{u}.{name}"));
        if rust.len() != py.len() {
            return Err(format!(
                "grad{u}.{name}: {} values vs {}",
                rust.len(),
                py.len()
            ));
        }
        let scale = py.iter().fold(0f64, |m, p| m.max(p.abs()));
        for (r, p) in rust.iter().zip(&py) {
            let d = (r - p).abs();
            let rel = d / scale.max(1e-12);
            worst = worst.max(rel);
            if d > 1e-6 * scale + 1e-12 {
                return Err(format!(
                    "gradient of {name} in update {u}: rust {r} vs torch {p} (tensor scale {scale:.3e})"
                ));
            }
        }
    }
    Ok(worst)
}

fn run_case(tag: &str, cfg: Config, spec: ObsSpec, action_dim: usize) {
    let mut agent = Agent::new(&cfg, spec, action_dim, Device::Cpu, 7).unwrap();
    agent.set_kind(Kind::Double);
    // Torch's generator is process-wide: the lock keeps another test's agent init (on another
    // thread) from drawing between the seed and the batch's draws.
    let init = cp3er_agent::init_lock();
    tch::manual_seed(11);
    let b = cfg.method.batch_size as i64;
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
    drop(init);
    let noises: Vec<_> = (0..UPDATES)
        .map(|_| agent.draw_noise(cfg.method.batch_size))
        .collect();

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
    for (u, noise) in noises.iter().enumerate() {
        let mut put = |name: &str, t: Tensor| tensors.push((format!("noise{u}.{name}"), t));
        if let (Some(s), Some(n)) = (&noise.shift_obs, &noise.shift_next) {
            put("shift_obs", s.shallow_clone());
            put("shift_next", n.shallow_clone());
        }
        put("next_action_z", f64t(&noise.next_action_z));
        put("target_u", f64t(&noise.target_u));
        put("target_eps", f64t(&noise.target_eps));
        put("actor_z", f64t(&noise.actor_z));
        put("consistency_z", f64t(&noise.consistency_z));
        put("k", Tensor::from_slice(&noise.k));
        if let Some(p) = &noise.proxy_action {
            put("proxy_action", f64t(p));
        }
    }
    let settings = serde_json::json!({
        "pixels": spec.pixels.is_some(),
        "actor_input": match cfg.method.actor_input { ActorInput::Trunk => "trunk", ActorInput::Raw => "raw" },
        "consistency_target": match cfg.method.consistency_target { ConsistencyTarget::Ema => "ema", ConsistencyTarget::Online => "online" },
        "proxy": match cfg.method.proxy { Proxy::Ppe => "ppe", Proxy::UniformReplay => "uniform-replay", Proxy::UniformAction => "uniform-action", Proxy::None => "none" },
        "sigma_min": cfg.method.sigma_min, "sigma_max": cfg.method.sigma_max, "sigma_data": cfg.method.sigma_data,
        "rho": cfg.method.rho, "num_noise_levels": cfg.method.num_noise_levels, "time_embed_dim": cfg.method.time_embed_dim,
        "critic_init_scale": cfg.method.critic_init_scale, "eta": cfg.method.eta, "tau": cfg.method.tau,
        "lr": cfg.method.lr, "beta1": cfg.method.adam_beta1, "beta2": cfg.method.adam_beta2, "eps": cfg.method.adam_eps,
        "updates": UPDATES,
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

    let losses = agent.losses(&batch, &noises[0]);
    let mut rust_grads = Vec::new();
    agent.set_recording_gradients(true);
    for noise in &noises {
        agent.update_with_noise(&batch, noise);
        let g = agent.last_gradients().iter();
        rust_grads.push(
            g.map(|(n, t)| (n.clone(), t.shallow_clone()))
                .collect::<Vec<_>>(),
        );
    }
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
    for (u, grads) in rust_grads.iter().enumerate() {
        assert_eq!(
            grads.len(),
            agent
                .named_weights()
                .iter()
                .filter(|(n, _)| !n.contains("target"))
                .count()
        );
        let worst = compare_gradients(&st, u, grads).unwrap_or_else(|e| panic!("{tag}: {e}"));
        println!("{tag}: update {u}: worst gradient difference {worst:.2e} of the tensor's scale");
        // The check sees a gradient's size: the same loss scaled by 2 (gradients doubled) fails.
        let doubled: Vec<(String, Tensor)> =
            grads.iter().map(|(n, g)| (n.clone(), g * 2.0)).collect();
        assert!(
            compare_gradients(&st, u, &doubled).is_err(),
            "{tag}: a doubled loss passed the gradient comparison"
        );
    }
    let mut worst = 0f64;
    for (name, t) in agent.named_weights() {
        let rust = Vec::<f64>::try_from(t.flatten(0, -1)).unwrap();
        let py = values(&st, &format!("after.{name}"));
        assert_eq!(rust.len(), py.len(), "{name}");
        for (r, p) in rust.iter().zip(&py) {
            worst = worst.max((r - p).abs());
            assert!(
                (r - p).abs() <= 1e-8,
                "{tag} {name} after {UPDATES} updates: rust {r} vs torch {p}"
            );
        }
    }
    println!("{tag}: worst weight difference after {UPDATES} updates {worst:.2e}");
    let _ = std::fs::remove_dir_all(&dir);
}

fn tiny() -> Config {
    let mut c = Config::preset("tiny").unwrap();
    c.method.batch_size = 6;
    c
}

#[test]
fn reference_pixels_trunk_ema_ppe() {
    run_case("trunk-ema-ppe", tiny(), ObsSpec::pixels(9, 20, 20), 3);
}

#[test]
fn reference_pixels_raw_online_uniform_action() {
    let cfg = {
        let mut c = tiny();
        c.method.actor_input = ActorInput::Raw;
        c.method.consistency_target = ConsistencyTarget::Online;
        c.method.proxy = Proxy::UniformAction;
        c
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
    let cfg = {
        let mut c = tiny();
        c.method.proxy = Proxy::None;
        c
    };
    run_case("state-none", cfg, ObsSpec::state(5), 2);
}
