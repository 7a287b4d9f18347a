//! Seconds per update of candidate CPU presets for pixels (both algorithms), the measurement
//! behind the `dmc-cpu` preset (docs/log/2026-12-14-pixel-path.md, docs/log/2026-12-22-frontier.md). Each candidate: median, min and max of
//! `--rounds` timed updates after one warm-up, one torch thread unless OMP_NUM_THREADS says.
//!
//! cargo run --release -p cp3er-agent --example update_time -- [--rounds 5] [--heap kept|default]
//!     [--only SIDE,CHANNELS,HIDDEN,BATCH | --states DIM] [--precision fp32|bf16]
//!
//! `--heap default` leaves glibc's malloc thresholds as they are (`scripts/bench_heap.py` runs
//! both); `--only` times one candidate, e.g. the pixel test's `32,16,128,128`; `--states DIM`
//! times instead the `dmc-states` preset's update on DIM-dimensional states (hopper: 15).
use cp3er_agent::{new_algorithm, Algo, Algorithm, Batch, Config, ObsSpec, Precision};
use std::time::Instant;
use tch::{Device, Kind, Tensor};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let value = |name: &str| cp3er_agent::bench_doc::flag_value(&args, name);
    match value("--heap").map(String::as_str) {
        None | Some("kept") => {
            cp3er_agent::heap::keep_freed_memory();
        }
        Some("default") => {}
        Some(other) => panic!("--heap {other}: expected kept or default"),
    }
    eprintln!(
        "float32 matmul: {:?}",
        cp3er_agent::matmul::onednn_fp32_matmul()
    );
    let rounds: usize = value("--rounds").and_then(|v| v.parse().ok()).unwrap_or(5);
    let only: Option<Vec<usize>> = value("--only").map(|v| {
        v.split(',')
            .map(|x| {
                x.parse()
                    .expect("--only SIDE,CHANNELS,HIDDEN,BATCH: integers")
            })
            .collect()
    });
    let precision: Precision = value("--precision")
        .map(|p| {
            p.parse()
                .unwrap_or_else(|e: String| panic!("--precision: {e}"))
        })
        .unwrap_or_default();
    if std::env::var_os("OMP_NUM_THREADS").is_none() {
        tch::set_num_threads(1);
    }
    if let Some(dim) = value("--states") {
        let dim = dim
            .parse()
            .unwrap_or_else(|_| panic!("--states DIM: an integer, got {dim}"));
        return states(dim, rounds, precision);
    }
    // (image side, encoder channels, hidden, batch): the paper's config first, then smaller.
    let candidates = [
        (84, 32, 1024, 256),
        (84, 32, 256, 128),
        (64, 32, 256, 128),
        (64, 16, 256, 128),
        (64, 16, 256, 64),
        (48, 16, 256, 128),
        (32, 16, 128, 128),
    ];
    println!(
        "| image | channels | hidden | batch | algo | s/update median (min-max) | h per 100k frames |"
    );
    println!("|---:|---:|---:|---:|---|---|---:|");
    let candidates: Vec<(usize, usize, usize, usize)> = match only.as_deref() {
        Some(&[side, ch, hid, b]) => vec![(side, ch, hid, b)],
        Some(_) => panic!("--only takes four integers: SIDE,CHANNELS,HIDDEN,BATCH"),
        None => candidates.to_vec(),
    };
    for (side, ch, hid, b) in candidates {
        for algo in [Algo::Cp3er, Algo::Drqv2] {
            let cfg = {
                let mut c = Config {
                    algo,
                    ..Config::default()
                };
                c.method.encoder_channels = ch;
                c.method.hidden_dim = hid;
                c.method.batch_size = b;
                c.method.precision = precision;
                c
            };
            let spec = ObsSpec::pixels(9, side, side);
            let mut agent = new_algorithm(&cfg, spec, 6, Device::Cpu, 0).expect("agent");
            let shape = [b as i64, 9, side as i64, side as i64];
            let (med, lo, hi) = time_updates(
                agent.as_mut(),
                &batch(
                    Tensor::randint(256, shape, (Kind::Uint8, Device::Cpu)),
                    Tensor::randint(256, shape, (Kind::Uint8, Device::Cpu)),
                ),
                rounds,
            );
            // 100k frames = 50k agent steps = 25k updates (action repeat 2, one per 2 steps).
            println!(
                "| {side} | {ch} | {hid} | {b} | {} | {med:.3} ({lo:.3}-{hi:.3}) | {:.1} |",
                algo.key(),
                med * 25_000.0 / 3600.0
            );
        }
    }
}

/// Seconds per update of the `dmc-states` preset (its latest version) on `dim`-dimensional
/// states, both algorithms, in the pixel table's format.
fn states(dim: usize, rounds: usize, precision: Precision) {
    println!("| states | hidden | batch | algo | s/update median (min-max) | h per 100k frames |");
    println!("|---:|---:|---:|---|---|---:|");
    for algo in [Algo::Cp3er, Algo::Drqv2] {
        let mut cfg = Config::preset("dmc-states").expect("the dmc-states preset");
        cfg.algo = algo;
        cfg.method.precision = precision;
        let (b, d) = (cfg.method.batch_size as i64, dim as i64);
        let mut agent = new_algorithm(&cfg, ObsSpec::state(dim), 6, Device::Cpu, 0).expect("agent");
        let (med, lo, hi) = time_updates(
            agent.as_mut(),
            &batch(
                Tensor::randn([b, d], (Kind::Float, Device::Cpu)),
                Tensor::randn([b, d], (Kind::Float, Device::Cpu)),
            ),
            rounds,
        );
        // Frames per update: action repeat times agent steps per update.
        let frames = (cfg.schedule.action_repeat * cfg.schedule.update_every_steps) as f64;
        println!(
            "| {dim} | {} | {b} | {} | {med:.4} ({lo:.4}-{hi:.4}) | {:.1} |",
            cfg.method.hidden_dim,
            algo.key(),
            med * 100_000.0 / frames / 3600.0
        );
    }
}

/// A batch of random transitions on `obs` and `next_obs` (their first dimension is the batch's),
/// action dim 6.
fn batch(obs: Tensor, next_obs: Tensor) -> Batch {
    let b = obs.size()[0];
    Batch {
        obs,
        next_obs,
        action: Tensor::rand([b, 6], (Kind::Float, Device::Cpu)) * 2.0 - 1.0,
        reward: Tensor::rand([b, 1], (Kind::Float, Device::Cpu)),
        discount: Tensor::full([b, 1], 0.99, (Kind::Float, Device::Cpu)),
    }
}

/// Median, min and max seconds of `rounds` updates on `batch` after one warm-up.
fn time_updates(agent: &mut dyn Algorithm, batch: &Batch, rounds: usize) -> (f64, f64, f64) {
    agent.update(batch);
    let mut t: Vec<f64> = (0..rounds)
        .map(|_| {
            let s = Instant::now();
            agent.update(batch);
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(f64::total_cmp);
    (t[t.len() / 2], t[0], t[t.len() - 1])
}
