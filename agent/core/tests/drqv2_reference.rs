//! DrQ-v2's update against an independent PyTorch reference (tests/reference/drqv2_reference.py,
//! written from DrQ-v2's paper and release) for the same weights, batch and noise, in float64:
//! the losses of each of 3 updates within 1e-6 relative, the gradients of the first update and
//! the weights after the third within 1e-8. Three Adam steps make the weights depend on the
//! gradients' sizes, not only their signs.
use cp3er_agent::checkpoint::write_file;
use cp3er_agent::{noise, Batch, Config, DrqV2, ObsSpec};
use std::collections::BTreeMap;
use std::path::PathBuf;
use tch::{Device, Kind, Tensor};

const UPDATES: usize = 3;

fn python() -> PathBuf {
    if let Ok(p) = std::env::var("CP3ER_PYTHON") {
        return p.into();
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/python")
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

fn batch(spec: ObsSpec, b: i64, a: i64) -> Batch {
    let mut rng = noise::rng_from_seed(17);
    let obs = |rng: &mut noise::AgentRng| match spec.pixels {
        Some((c, h, w)) => {
            let n = b as usize * c * h * w;
            let v: Vec<u8> = noise::ints(rng, n, 0, 255)
                .into_iter()
                .map(|x| x as u8)
                .collect();
            Tensor::from_slice(&v).view([b, c as i64, h as i64, w as i64])
        }
        None => {
            let d = spec.state_dim.unwrap();
            Tensor::from_slice(&noise::normals(rng, b as usize * d)).view([b, d as i64])
        }
    };
    let u = |rng: &mut noise::AgentRng, k: i64, lo: f32| {
        Tensor::from_slice(&noise::uniforms(rng, (b * k) as usize, lo, 1.0)).view([b, k])
    };
    Batch {
        obs: obs(&mut rng),
        next_obs: obs(&mut rng),
        action: u(&mut rng, a, -1.0),
        reward: u(&mut rng, 1, 0.0),
        discount: u(&mut rng, 1, 0.5),
    }
}

fn run_case(tag: &str, cfg: Config, spec: ObsSpec, action_dim: usize, step: u64) {
    let mut agent = DrqV2::new(&cfg, spec, action_dim, Device::Cpu, 7).unwrap();
    agent.set_kind(Kind::Double);
    agent.set_step(step);
    let b = cfg.method.batch_size as i64;
    let batch = batch(spec, b, action_dim as i64);
    let noises: Vec<_> = (0..UPDATES)
        .map(|_| agent.draw_noise(cfg.method.batch_size))
        .collect();
    let f64t = |t: &Tensor| t.to_kind(Kind::Double);
    let obs_t = |t: &Tensor| {
        if spec.pixels.is_some() {
            t.shallow_clone()
        } else {
            f64t(t)
        }
    };
    let mut tensors: Vec<(String, Tensor)> = agent.named_weights();
    tensors.push(("batch.obs".into(), obs_t(&batch.obs)));
    tensors.push(("batch.next_obs".into(), obs_t(&batch.next_obs)));
    tensors.push(("batch.action".into(), f64t(&batch.action)));
    tensors.push(("batch.reward".into(), f64t(&batch.reward)));
    tensors.push(("batch.discount".into(), f64t(&batch.discount)));
    for (i, n) in noises.iter().enumerate() {
        if let (Some(s), Some(x)) = (&n.shift_obs, &n.shift_next) {
            tensors.push((format!("noise.{i}.shift_obs"), s.shallow_clone()));
            tensors.push((format!("noise.{i}.shift_next"), x.shallow_clone()));
        }
        tensors.push((format!("noise.{i}.next_z"), f64t(&n.next_z)));
        tensors.push((format!("noise.{i}.actor_z"), f64t(&n.actor_z)));
    }
    let (std, clip) = (agent.stddev(), cfg.drqv2.stddev_clip);
    let settings = serde_json::json!({
        "pixels": spec.pixels.is_some(), "updates": UPDATES, "pad": cfg.method.shift_pad,
        "std": std, "clip": clip, "tau": cfg.method.tau,
        "lr": cfg.method.lr, "beta1": cfg.method.adam_beta1, "beta2": cfg.method.adam_beta2, "eps": cfg.method.adam_eps,
    });
    let dir = std::env::temp_dir().join(format!("cp3er-drq-ref-{}-{tag}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (input, output) = (dir.join("in.safetensors"), dir.join("out.safetensors"));
    let mut meta = BTreeMap::new();
    meta.insert("settings".to_string(), settings.to_string());
    write_file(&input, &tensors, meta).unwrap();
    let script =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/reference/drqv2_reference.py");
    let out = std::process::Command::new(python())
        .arg(&script)
        .arg(&input)
        .arg(&output)
        .output()
        .expect("running the venv's python (set CP3ER_PYTHON to override)");
    assert!(
        out.status.success(),
        "drqv2_reference.py failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let bytes = std::fs::read(&output).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let close = |name: &str, rust: f64| {
        let py = values(&st, name)[0];
        let rel = (rust - py).abs() / py.abs().max(1e-12);
        println!("{tag} {name}: rust {rust:.12e} torch {py:.12e} rel {rel:.2e}");
        assert!(
            rel <= 1e-6,
            "{tag} {name}: rust {rust} vs torch {py} (rel {rel})"
        );
    };
    let near = |what: &str, name: &str, t: &Tensor, key: &str| {
        let rust = Vec::<f64>::try_from(t.flatten(0, -1)).unwrap();
        let py = values(&st, key);
        assert_eq!(rust.len(), py.len(), "{name}");
        let scale = py.iter().fold(0f64, |m, v| m.max(v.abs())).max(1e-3);
        for (r, p) in rust.iter().zip(&py) {
            assert!(
                (r - p).abs() <= 1e-8 * scale.max(1.0),
                "{tag} {what} {name}: rust {r} vs torch {p}"
            );
        }
    };
    for (i, n) in noises.iter().enumerate() {
        let (m, grads) = agent.update_with_grads(&batch, n);
        assert!(!m.critic_skipped && !m.actor_skipped);
        close(&format!("loss.{i}.critic"), m.critic_loss);
        close(&format!("loss.{i}.actor"), m.actor_loss);
        close(&format!("loss.{i}.mean_q"), m.mean_q);
        close(&format!("loss.{i}.actor_q"), m.actor_q);
        if i == 0 {
            for (name, g) in &grads {
                near("gradient", name, g, &format!("grad.{name}"));
            }
        }
    }
    for (name, t) in agent.named_weights() {
        near(
            "weight after 3 updates",
            &name,
            &t,
            &format!("after.{name}"),
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

fn tiny() -> Config {
    let mut c = Config::preset("tiny").unwrap();
    c.method.batch_size = 6;
    c.method.lr = 1e-3;
    c
}

#[test]
fn drqv2_reference_pixels() {
    // Step 300 of linear(1.0,0.1,1000): std 0.73, so the 0.3 clip binds for most samples.
    let cfg = {
        let mut c = tiny();
        c.drqv2.stddev_schedule = "linear(1.0,0.1,1000)".into();
        c
    };
    run_case("pixels", cfg, ObsSpec::pixels(9, 20, 20), 3, 300);
}

#[test]
fn drqv2_reference_state() {
    run_case("state", tiny(), ObsSpec::state(5), 2, 0);
}
