//! Where an update's time goes: each phase of `Agent::update` timed (median of `--rounds`), its
//! FLOPs counted from the shapes, and the same kernels (the encoder's convolutions, the trunk's
//! matrix product) timed alone on the same core in the same run.
//!
//! cargo run --release -p cp3er-agent --example update_phases -- [--only SIDE,CHANNELS,HIDDEN,BATCH]
//!     [--rounds 15] [--write]
//!
//! Both precisions are timed (bf16 only where the CPU has it).
//!
//! The default case is `dmc-cpu` at 64x64 (16 channels, hidden 128, batch 128, action dim 6).
//! One torch thread unless OMP_NUM_THREADS says. `--write` rewrites the `update-phases` section
//! of docs/benchmarks.md.
use cp3er_agent::{Agent, Batch, Config, ObsSpec, Precision};
use std::collections::BTreeMap;
use std::time::Instant;
use tch::{Device, Kind, Tensor};

const ACTION_DIM: i64 = 6;

fn median(mut v: Vec<f64>) -> (f64, f64, f64) {
    v.sort_by(f64::total_cmp);
    (v[v.len() / 2], v[0], v[v.len() - 1])
}

/// The CPU, its core count, the kernel and the load, from /proc.
fn machine() -> String {
    let read = |p: &str| std::fs::read_to_string(p).unwrap_or_default();
    let cpu = read("/proc/cpuinfo")
        .lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.split(':').nth(1))
        .map_or("unknown CPU".into(), |s| s.trim().to_string());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let kernel = read("/proc/sys/kernel/osrelease");
    let load = read("/proc/loadavg");
    format!(
        "{cpu}, {cores} CPU(s) available to the process, Linux {}, bf16 {}; 1-min load average {} at the start (the cores \
         are shared)",
        kernel.trim(),
        if cp3er_agent::encoder::native_bf16(Device::Cpu) {
            "native"
        } else {
            "absent"
        },
        load.split_whitespace().next().unwrap_or("?")
    )
}

/// Median seconds of `f` over `rounds` calls after two warm-ups.
fn time(rounds: usize, mut f: impl FnMut()) -> f64 {
    f();
    f();
    median(
        (0..rounds)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .collect(),
    )
    .0
}

/// Forward FLOPs (2 per multiply-add) of the encoder's four 3x3 convs on one image, per conv.
fn conv_flops(side: i64, ch: i64) -> Vec<(i64, i64, i64, i64, f64)> {
    // (in channels, out channels, input side, stride, FLOPs)
    let mut out = Vec::new();
    let (mut s, mut c_in) = (side, 9);
    for (i, stride) in [2, 1, 1, 1].into_iter().enumerate() {
        let o = (s - 3) / stride + 1;
        out.push((c_in, ch, s, stride, 2.0 * (o * o * ch * c_in * 9) as f64));
        let _ = i;
        s = o;
        c_in = ch;
    }
    out
}

/// FLOPs of a Linear layer's forward on `b` rows.
fn lin(b: i64, i: i64, o: i64) -> f64 {
    2.0 * (b * i * o) as f64
}

/// FLOPs per phase, from the shapes (forward = 1x, backward = 2x where both the weight and the
/// input gradient are formed).
fn phase_flops(cfg: &Config, side: i64) -> BTreeMap<&'static str, f64> {
    let b = cfg.method.batch_size as i64;
    let (f, h, k, m) = (
        cfg.method.feature_dim as i64,
        cfg.method.hidden_dim as i64,
        cfg.method.num_mixtures as i64,
        cfg.method.num_target_samples as i64,
    );
    let ch = cfg.method.encoder_channels as i64;
    let convs = conv_flops(side, ch);
    let enc: f64 = convs.iter().map(|c| c.4).sum::<f64>() * b as f64;
    // The backward forms every weight gradient and the input gradients of convs 1-3 (the
    // pixels need none).
    let enc_back = enc + convs[1..].iter().map(|c| c.4).sum::<f64>() * b as f64;
    let o = (side - 3) / 2 + 1 - 6;
    let repr = ch * o * o;
    let td = cfg.method.time_embed_dim as i64;
    let a = ACTION_DIM;
    let critic = lin(b, repr, f) + lin(b, f + a, h) + lin(b, h, h) + 3.0 * lin(b, h, k);
    let trunk = lin(b, repr, f);
    let mlp = lin(b, a + td + f, h) + 2.0 * lin(b, h, h) + lin(b, h, a) + lin(b, td, 2 * td) * 2.0;
    let mog_samples = (b * m * k * 8) as f64;
    let mut p = BTreeMap::new();
    p.insert("encoder", enc);
    p.insert("encoder_next", enc);
    p.insert("critic_target", trunk + mlp + critic + mog_samples);
    p.insert("critic_forward", critic + (b * m * k * 10) as f64);
    p.insert("critic_backward", 2.0 * critic + enc_back);
    // Q term (policy sample + critic) and L_c (online + EMA target denoiser).
    p.insert("actor_forward", trunk + 3.0 * mlp + critic + trunk);
    p.insert("actor_backward", 2.0 * (trunk + 2.0 * mlp + critic));
    p
}

/// (phase, median seconds) in the update's order.
type Phases = Vec<(&'static str, f64)>;

/// Per-phase median seconds (in the update's order) and the updates' median, min and max, of
/// `rounds` updates of an agent at `cfg` after two warm-ups.
fn profile(cfg: &Config, side: i64, rounds: usize) -> (Phases, (f64, f64, f64)) {
    let b = cfg.method.batch_size as i64;
    let spec = ObsSpec::pixels(9, side as usize, side as usize);
    let mut agent = Agent::new(cfg, spec, ACTION_DIM as usize, Device::Cpu, 0).expect("agent");
    let px = [b, 9, side, side];
    let batch = Batch {
        obs: Tensor::randint(256, px, (Kind::Uint8, Device::Cpu)),
        next_obs: Tensor::randint(256, px, (Kind::Uint8, Device::Cpu)),
        action: Tensor::rand([b, ACTION_DIM], (Kind::Float, Device::Cpu)) * 2.0 - 1.0,
        reward: Tensor::rand([b, 1], (Kind::Float, Device::Cpu)),
        discount: Tensor::full([b, 1], 0.99, (Kind::Float, Device::Cpu)),
    };
    agent.set_profiling(true);
    for _ in 0..2 {
        agent.update(&batch);
    }
    let mut totals = Vec::new();
    let mut phases: BTreeMap<&'static str, Vec<f64>> = BTreeMap::new();
    let mut order: Vec<&'static str> = Vec::new();
    for _ in 0..rounds {
        let t = Instant::now();
        agent.update(&batch);
        totals.push(t.elapsed().as_secs_f64());
        for &(name, s) in agent.phase_times() {
            if !order.contains(&name) {
                order.push(name);
            }
            phases.entry(name).or_default().push(s);
        }
    }
    let per_phase = order
        .iter()
        .map(|n| (*n, median(phases[n].clone()).0))
        .collect();
    (per_phase, median(totals))
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let value = |name: &str| cp3er_agent::bench_doc::flag_value(&args, name);
    cp3er_agent::heap::keep_freed_memory();
    eprintln!(
        "float32 matmul: {:?}",
        cp3er_agent::matmul::onednn_fp32_matmul()
    );
    if std::env::var_os("OMP_NUM_THREADS").is_none() {
        tch::set_num_threads(1);
    }
    let rounds: usize = value("--rounds").and_then(|v| v.parse().ok()).unwrap_or(15);
    let shape: Vec<i64> = value("--only")
        .map(String::as_str)
        .unwrap_or("64,16,128,128")
        .split(',')
        .map(|x| {
            x.parse()
                .expect("--only SIDE,CHANNELS,HIDDEN,BATCH: integers")
        })
        .collect();
    let [side, ch, hid, b] = shape[..] else {
        panic!("--only takes four integers: SIDE,CHANNELS,HIDDEN,BATCH")
    };
    let cfg = |precision| {
        let mut c = Config::preset("dmc-cpu").expect("preset");
        c.method.encoder_channels = ch as usize;
        c.method.hidden_dim = hid as usize;
        c.method.batch_size = b as usize;
        c.method.precision = precision;
        c
    };
    let bf16 = cp3er_agent::encoder::native_bf16(Device::Cpu);
    let (p32, t32) = profile(&cfg(Precision::Fp32), side, rounds);
    let (p16, t16) = if bf16 {
        profile(&cfg(Precision::Bf16), side, rounds)
    } else {
        (Vec::new(), (f64::NAN, f64::NAN, f64::NAN))
    };
    let flops = phase_flops(&cfg(Precision::Fp32), side);
    let mut out = String::new();
    let w = |out: &mut String, s: String| {
        println!("{s}");
        out.push_str(&s);
        out.push('\n');
    };
    w(
        &mut out,
        "## Where an update's time goes at 64x64 (`update_phases`)\n".into(),
    );
    w(
        &mut out,
        format!(
            "Command: `OMP_NUM_THREADS=1 taskset -c 1 cargo run --release -p cp3er-agent --example \
             update_phases -- --only {side},{ch},{hid},{b} --rounds {rounds} --write`.\nMachine: {}.\n",
            machine()
        ),
    );
    w(
        &mut out,
        format!(
            "Case: {side}x{side} pixels (9 channels), {ch} conv channels, hidden {hid}, batch {b}, \
             action dim {ACTION_DIM}, `dmc-cpu` otherwise; {rounds} timed updates per precision \
             after 2 warm-ups, one torch thread{}. GFLOP counted from the shapes (2 per \
             multiply-add; a backward that forms weight and input gradients counts twice the \
             forward).\n",
            if bf16 { "" } else { " (this CPU has no bf16: fp32 only)" }
        ),
    );
    w(
        &mut out,
        "| phase | GFLOP | fp32 ms | fp32 share | fp32 GFLOP/s | bf16 ms | bf16 GFLOP/s |".into(),
    );
    w(&mut out, "|---|---:|---:|---:|---:|---:|---:|".into());
    let rate = |fl: f64, s: f64| {
        if fl > 0.0 && s.is_finite() {
            format!("{:.0}", fl / s / 1e9)
        } else {
            "-".into()
        }
    };
    let mut flop_total = 0.0;
    for (name, s32) in &p32 {
        let fl = flops.get(name).copied().unwrap_or(0.0);
        flop_total += fl;
        let s16 = p16
            .iter()
            .find(|(n, _)| n == name)
            .map_or(f64::NAN, |p| p.1);
        w(
            &mut out,
            format!(
                "| {name} | {:.2} | {:.1} | {:.0}% | {} | {:.1} | {} |",
                fl / 1e9,
                s32 * 1e3,
                100.0 * s32 / t32.0,
                rate(fl, *s32),
                s16 * 1e3,
                rate(fl, s16)
            ),
        );
    }
    w(
        &mut out,
        format!(
            "| **update** (median [min, max]) | {:.2} | **{:.1}** [{:.1}, {:.1}] | 100% | {} | **{:.1}** [{:.1}, {:.1}] | {} |\n",
            flop_total / 1e9,
            t32.0 * 1e3,
            t32.1 * 1e3,
            t32.2 * 1e3,
            rate(flop_total, t32.0),
            t16.0 * 1e3,
            t16.1 * 1e3,
            t16.2 * 1e3,
            rate(flop_total, t16.0)
        ),
    );
    kernels_alone(&mut out, &w, side, ch, b, rounds);
    if args.iter().any(|a| a == "--write") {
        match cp3er_agent::bench_doc::write_section("update-phases", &out) {
            Ok(p) => println!("wrote {}", p.display()),
            Err(e) => eprintln!("could not write docs/benchmarks.md: {e}"),
        }
    }
}

/// The encoder's convolutions and the trunk's product alone, at the update's shapes, in fp32
/// and bf16, channels-last.
fn kernels_alone(
    out: &mut String,
    w: &dyn Fn(&mut String, String),
    side: i64,
    ch: i64,
    b: i64,
    rounds: usize,
) {
    w(
        out,
        format!(
            "The same kernels alone (batch {b}, channels-last, one thread; forward, and backward \
             forming the weight and input gradients):\n"
        ),
    );
    w(
        out,
        "| kernel | GFLOP | fp32 ms | fp32 GFLOP/s | bf16 ms | bf16 GFLOP/s |".into(),
    );
    w(out, "|---|---:|---:|---:|---:|---:|".into());
    tch::manual_seed(0);
    for (i, (c_in, c_out, s, stride, fl)) in conv_flops(side, ch).into_iter().enumerate() {
        let fl = fl * b as f64;
        let mut row = |what: &str, backward: bool| {
            let mut cells = Vec::new();
            for kind in [Kind::Float, Kind::BFloat16] {
                let x = cp3er_agent::adam::channels_last(&Tensor::randn(
                    [b, c_in, s, s],
                    (kind, Device::Cpu),
                ))
                .set_requires_grad(backward && i > 0);
                let wt = cp3er_agent::adam::channels_last(&Tensor::randn(
                    [c_out, c_in, 3, 3],
                    (kind, Device::Cpu),
                ))
                .set_requires_grad(backward);
                let bias = Tensor::zeros([c_out], (kind, Device::Cpu)).set_requires_grad(backward);
                let sec = if backward {
                    let y = x.conv2d(&wt, Some(&bias), [stride, stride], [0, 0], [1, 1], 1);
                    let g = y.ones_like();
                    time(rounds, || {
                        let mut inputs = vec![&wt, &bias];
                        if i > 0 {
                            inputs.push(&x);
                        }
                        let _ = Tensor::run_backward(&[&y], &inputs, true, false);
                        let _ = &g;
                    })
                } else {
                    tch::no_grad(|| {
                        time(rounds, || {
                            let _ = x.conv2d(&wt, Some(&bias), [stride, stride], [0, 0], [1, 1], 1);
                        })
                    })
                };
                cells.push(sec);
            }
            let f = if backward {
                fl * if i > 0 { 2.0 } else { 1.0 }
            } else {
                fl
            };
            w(
                out,
                format!(
                    "| conv{i} {c_in}->{c_out} {s}x{s} stride {stride} {what} | {:.2} | {:.2} | {:.0} | {:.2} | {:.0} |",
                    f / 1e9,
                    cells[0] * 1e3,
                    f / cells[0] / 1e9,
                    cells[1] * 1e3,
                    f / cells[1] / 1e9
                ),
            );
        };
        row("forward", false);
        row("backward", true);
    }
    let o = (side - 3) / 2 + 1 - 6;
    let repr = ch * o * o;
    let mut cells = Vec::new();
    for kind in [Kind::Float, Kind::BFloat16] {
        let x = Tensor::randn([b, repr], (kind, Device::Cpu));
        let wt = Tensor::randn([50, repr], (kind, Device::Cpu));
        cells.push(tch::no_grad(|| {
            time(rounds, || {
                let _ = x.matmul(&wt.tr());
            })
        }));
    }
    let fl = lin(b, repr, 50);
    w(
        out,
        format!(
            "| trunk {repr}->50 forward | {:.2} | {:.2} | {:.0} | {:.2} | {:.0} |\n",
            fl / 1e9,
            cells[0] * 1e3,
            fl / cells[0] / 1e9,
            cells[1] * 1e3,
            fl / cells[1] / 1e9
        ),
    );
}
