//! Benchmark of the agent for the paper's DMC-medium config (batch 256, 9x84x84, action dim 6,
//! hidden 1024, feature 50): time per update, time to sample and assemble a batch, time per
//! single-observation action, and resident memory per stored transition after filling 100k.
//!
//! cargo run --release -p cp3er-agent --example bench -- [--device auto|cpu|cuda] [--quick] [--no-write]
//!
//! Rewrites only its own section of docs/benchmarks.md (between the agent markers).
//!
//! `bench --serve [--device cpu|cuda] [--threads N]` instead serves timed updates to
//! scripts/bench_update.py, which runs the PyTorch reference beside it: one JSON object per
//! line on stdin, one reply per line on stdout. `bench --heap-tunables` prints the C heap
//! thresholds the agent sets, as `GLIBC_TUNABLES`, for the PyTorch side.
//! - `{"cmd": "case", "actor_input": "raw"|"trunk", "target": "online"|"ema", "batch": B,
//!   "channels_last": bool (optional)}`: a fresh agent (dmc-medium config otherwise: 9x84x84, action dim
//!   6, hidden 1024, feature 50) and a random batch; replies `{"init_s": ...}`.
//! - `{"cmd": "run", "updates": N}`: N updates on that batch; replies `{"times": [s, ...],
//!   "phases": [{"phase": s, ...}, ...], "host_syncs_per_update": x}`.
//! - `{"cmd": "quit"}`.
use cp3er_agent::{
    ActorInput, Agent, Batch, Config, ConsistencyTarget, ObsRef, ObsSpec, Replay, Transition,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::io::BufRead;
use std::time::Instant;
use tch::{Device, Kind, Tensor};

fn rss_bytes() -> u64 {
    let statm = std::fs::read_to_string("/proc/self/statm").unwrap_or_default();
    let pages: u64 = statm
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    pages * 4096
}

fn machine(device: Device) -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(0);
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let load = load.split_whitespace().next().unwrap_or("?").to_string();
    let allowed = std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("Cpus_allowed_list"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "?".into());
    let mut m = format!(
        "{cpu}, {cores} cores available (CPUs {allowed}), torch threads {}, 1-min load average {load} at the end of the run (the cores are shared)",
        tch::get_num_threads()
    );
    if let Device::Cuda(_) = device {
        let gpu = std::process::Command::new("nvidia-smi")
            .args(["--query-gpu=name", "--format=csv,noheader"])
            .output()
            .ok()
            .map(|o| {
                String::from_utf8_lossy(&o.stdout)
                    .lines()
                    .next()
                    .unwrap_or("")
                    .trim()
                    .to_string()
            })
            .unwrap_or_else(|| "CUDA GPU".into());
        m = format!("{gpu} (CUDA); host {m}");
    }
    m
}

/// A timed update case of `--serve`.
struct Case {
    agent: Agent,
    batch: Batch,
}

fn serve(device: Device) -> Result<(), Box<dyn std::error::Error>> {
    let mut case: Option<Case> = None;
    let stdin = std::io::stdin();
    for line in stdin.lock().lines() {
        let line = line?;
        if line.trim().is_empty() {
            continue;
        }
        let cmd: serde_json::Value = serde_json::from_str(&line)?;
        let reply = match cmd["cmd"].as_str().unwrap_or("") {
            "case" => {
                drop(case.take()); // free the previous agent first
                let t = Instant::now();
                let actor_input = match cmd["actor_input"].as_str() {
                    Some("raw") => ActorInput::Raw,
                    Some("trunk") => ActorInput::Trunk,
                    other => return Err(format!("actor_input {other:?}: raw or trunk").into()),
                };
                let consistency_target = match cmd["target"].as_str() {
                    Some("online") => ConsistencyTarget::Online,
                    Some("ema") => ConsistencyTarget::Ema,
                    other => return Err(format!("target {other:?}: online or ema").into()),
                };
                let b = cmd["batch"].as_u64().ok_or("batch: a positive integer")? as i64;
                let cfg = {
                    let mut c = Config::preset("dmc-medium")?;
                    c.method.actor_input = actor_input;
                    c.method.consistency_target = consistency_target;
                    c.method.batch_size = b as usize;
                    c.method.dormant_every = 0;
                    c
                };
                let mut agent = Agent::new(&cfg, ObsSpec::pixels(9, 84, 84), 6, device, 0)?;
                // Absent: the agent's default layout (channels-last on the CPU).
                if let Some(cl) = cmd["channels_last"].as_bool() {
                    agent.set_channels_last(cl);
                }
                tch::manual_seed(1);
                let cpu = Device::Cpu;
                let px = [b, 9, 84, 84];
                let batch = Batch {
                    obs: Tensor::randint(256, px, (Kind::Uint8, cpu)),
                    next_obs: Tensor::randint(256, px, (Kind::Uint8, cpu)),
                    action: Tensor::rand([b, 6], (Kind::Float, cpu)) * 2.0 - 1.0,
                    reward: Tensor::rand([b, 1], (Kind::Float, cpu)),
                    discount: Tensor::rand([b, 1], (Kind::Float, cpu)) * 0.99,
                };
                case = Some(Case { agent, batch });
                serde_json::json!({ "init_s": t.elapsed().as_secs_f64() })
            }
            "run" => {
                let c = case.as_mut().ok_or("run before case")?;
                let n = cmd["updates"].as_u64().unwrap_or(1);
                // On a GPU the per-phase marks wait for the device: time the updates without
                // them, then one more update with them for the breakdown.
                let profile_all = device == Device::Cpu;
                c.agent.set_profiling(profile_all);
                let syncs0 = c.agent.host_syncs();
                let (mut times, mut phases) = (Vec::new(), Vec::new());
                for _ in 0..n {
                    let t = Instant::now();
                    let m = c.agent.update(&c.batch);
                    times.push(t.elapsed().as_secs_f64());
                    if m.critic_skipped || m.actor_skipped {
                        return Err("a benchmark update was skipped (non-finite)".into());
                    }
                    if profile_all {
                        phases.push(phase_map(c.agent.phase_times()));
                    }
                }
                let syncs = (c.agent.host_syncs() - syncs0) as f64 / n.max(1) as f64;
                if !profile_all {
                    c.agent.set_profiling(true);
                    c.agent.update(&c.batch);
                    phases.push(phase_map(c.agent.phase_times()));
                    c.agent.set_profiling(false);
                }
                serde_json::json!({
                    "times": times,
                    "phases": phases,
                    "host_syncs_per_update": syncs,
                })
            }
            "quit" => break,
            other => return Err(format!("unknown command {other:?}").into()),
        };
        println!("{reply}");
    }
    Ok(())
}

fn phase_map(p: &[(&'static str, f64)]) -> serde_json::Value {
    serde_json::Value::Object(
        p.iter()
            .map(|(k, v)| (k.to_string(), serde_json::json!(v)))
            .collect(),
    )
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.iter().any(|a| a == "--heap-tunables") {
        println!("{}", cp3er_agent::heap::glibc_tunables());
        return Ok(());
    }
    cp3er_agent::heap::keep_freed_memory();
    eprintln!(
        "float32 matmul: {:?}",
        cp3er_agent::matmul::onednn_fp32_matmul()
    );
    if args.iter().any(|a| a == "--serve") {
        let arg = |name: &str| {
            args.iter()
                .position(|a| a == name)
                .and_then(|i| args.get(i + 1))
                .cloned()
        };
        if let Some(n) = arg("--threads") {
            tch::set_num_threads(n.parse()?);
        }
        let device = match arg("--device").as_deref() {
            Some("cuda") => Device::Cuda(0),
            Some("cpu") | None => Device::Cpu,
            Some(other) => return Err(format!("--device {other}: cpu or cuda").into()),
        };
        return serve(device);
    }
    let quick = args.iter().any(|a| a == "--quick");
    let no_write = args.iter().any(|a| a == "--no-write");
    let dev_arg = args
        .iter()
        .position(|a| a == "--device")
        .and_then(|i| args.get(i + 1))
        .map(String::as_str)
        .unwrap_or("auto");
    let device = match dev_arg {
        "cpu" => Device::Cpu,
        "cuda" => Device::Cuda(0),
        _ => Device::cuda_if_available(),
    };
    let cfg = Config::preset("dmc-medium")?;
    let (c, h, w, a) = (9usize, 84usize, 84usize, 6usize);
    let spec = ObsSpec::pixels(c, h, w);
    let fill = if quick { 10_000 } else { 100_000 };
    let n_updates = if quick { 2 } else { 5 };
    println!("device {device:?}, quick {quick}");

    // Replay: fill from 4 interleaved streams with 500-step episodes.
    let rss0 = rss_bytes();
    let mut replay = Replay::new(
        cfg.method.replay_capacity,
        spec,
        cfg.schedule.frame_stack,
        a,
        cfg.method.nstep,
        cfg.method.gamma,
        cfg.method.sampler(),
    )?;
    let frame = 3 * h * w;
    let streams = 4;
    let mut stacks: Vec<Vec<u8>> = (0..streams).map(|s| vec![s as u8; c * h * w]).collect();
    for (s, st) in stacks.iter().enumerate() {
        replay.start_episode(
            s,
            ObsRef {
                pixels: Some(st),
                state: None,
            },
        )?;
    }
    let action = vec![0.1f32; a];
    let mut x = 1u32;
    for i in 0..fill {
        let s = i % streams;
        let st = &mut stacks[s];
        st.copy_within(frame.., 0);
        for p in st[(cfg.schedule.frame_stack - 1) * frame..].iter_mut() {
            x = x.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            *p = (x >> 24) as u8;
        }
        let end = (i / streams) % 500 == 499;
        replay.push(
            s,
            Transition {
                action: &action,
                reward: 1.0,
                discount: 1.0,
                next_obs: ObsRef {
                    pixels: Some(st),
                    state: None,
                },
                terminated: false,
                truncated: end,
            },
        )?;
        if end {
            replay.start_episode(
                s,
                ObsRef {
                    pixels: Some(st),
                    state: None,
                },
            )?;
        }
    }
    let rss1 = rss_bytes();
    let per_transition = (rss1.saturating_sub(rss0)) as f64 / fill as f64;
    let scalars = 4 * a + 4 + 4 + 1 + 1 + 4 * 8 + 8;
    let target = 1.05 * frame as f64 + scalars as f64;
    drop(stacks);

    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let _ = replay.sample(cfg.method.batch_size, &mut rng)?;
    let n_samples = if quick { 5 } else { 20 };
    let t = Instant::now();
    let mut batch = None;
    for _ in 0..n_samples {
        batch = Some(replay.sample(cfg.method.batch_size, &mut rng)?);
    }
    let sample_s = t.elapsed().as_secs_f64() / n_samples as f64;
    let batch = batch.ok_or("no batch")?;

    let mut agent = Agent::new(&cfg, spec, a, device, 0)?;
    agent.update(&batch); // warm-up
    if let Device::Cuda(_) = device {
        tch::Cuda::synchronize(0);
    }
    let t = Instant::now();
    for _ in 0..n_updates {
        let m = agent.update(&batch);
        let _ = m.critic_loss; // metrics are read back to the host: the update is complete.
    }
    let update_s = t.elapsed().as_secs_f64() / n_updates as f64;

    let obs = Tensor::randint(
        256,
        [1, c as i64, h as i64, w as i64],
        (Kind::Uint8, Device::Cpu),
    );
    let _ = agent.act(&obs, false);
    let n_act = if quick { 20 } else { 100 };
    let t = Instant::now();
    for _ in 0..n_act {
        let _ = agent.act(&obs, false);
    }
    let act_s = t.elapsed().as_secs_f64() / n_act as f64;

    let mode = if quick { " --quick" } else { "" };
    let dev_flag = match device {
        Device::Cpu => "cpu",
        _ => "cuda",
    };
    let env = match std::env::var("OMP_NUM_THREADS") {
        Ok(n) => format!("OMP_NUM_THREADS={n} "),
        Err(_) => String::new(),
    };
    let text = format!(
        "## Agent (`cp3er-agent`)\n\n\
         Machine: {}.\n\n\
         Command: `{env}cargo run --release -p cp3er-agent --example bench -- --device {dev_flag}{mode}`\n\
         (DMC-medium config: batch 256, 9x84x84 pixels, action dim 6, hidden 1024, feature 50,\n\
         trunk actor input, EMA consistency target, PPE replay of capacity 1e6).\n\n\
         | measure | value |\n|---|---|\n\
         | time per full update (critic + actor + soft update), mean of {n_updates} | {:.1} ms |\n\
         | time to sample and assemble one batch of 256, mean of {n_samples} | {:.2} ms ({:.2}% of an update; target < 5%) |\n\
         | time per single-observation action, mean of {n_act} | {:.2} ms |\n\
         | resident memory per stored transition after {fill} transitions | {:.0} bytes (one frame {frame} B; target <= 1.05 x frame + scalars = {:.0} B) |\n\n",
        machine(device),
        update_s * 1e3,
        sample_s * 1e3,
        100.0 * sample_s / update_s,
        act_s * 1e3,
        per_transition,
        target,
    );
    print!("{text}");
    if !no_write {
        let p = cp3er_agent::bench_doc::write_section("agent", &text)?;
        println!("wrote {}", p.display());
    }
    Ok(())
}
