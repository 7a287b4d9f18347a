//! `heap::keep_freed_memory`: an update at the pixel test's sizes reuses the pages of the last
//! update's tensors (where glibc's defaults may give them back to the kernel after each update
//! and fault them in again). Its own test binary: the settings are process-wide.
#![cfg(all(target_os = "linux", target_env = "gnu"))]

use cp3er_agent::heap::{keep_freed_memory, HeapTuning};
use cp3er_agent::{noise, Agent, Batch, Config, ObsSpec};
use tch::{Device, Kind, Tensor};

/// This thread's minor page faults so far (the update runs on the calling thread with one torch
/// thread).
fn minor_faults() -> i64 {
    // SAFETY: getrusage writes the struct it is given.
    unsafe {
        let mut u: libc::rusage = std::mem::zeroed();
        assert_eq!(libc::getrusage(libc::RUSAGE_THREAD, &mut u), 0);
        u.ru_minflt
    }
}

/// A batch of `b` random 9x32x32 stacks and 2-dim actions, from a seeded stream.
fn batch(b: i64) -> Batch {
    let mut rng = noise::rng_from_seed(3);
    let n = (b * 9 * 32 * 32) as usize;
    let mut px = || {
        let v: Vec<u8> = noise::ints(&mut rng, n, 0, 255)
            .into_iter()
            .map(|x| x as u8)
            .collect();
        Tensor::from_slice(&v).view([b, 9, 32, 32])
    };
    let (obs, next_obs) = (px(), px());
    Batch {
        obs,
        next_obs,
        action: Tensor::zeros([b, 2], (Kind::Float, Device::Cpu)),
        reward: Tensor::ones([b, 1], (Kind::Float, Device::Cpu)),
        discount: Tensor::full([b, 1], 0.99, (Kind::Float, Device::Cpu)),
    }
}

/// The fewest minor page faults of 5 updates, after 2 that warm the heap up. The fewest, not
/// the median: on a loaded machine the kernel's proactive reclaim can page out the kept pages
/// between two updates (the test command of 2026-12-20 saw a median of 1135 with the thresholds
/// set, where the fewest was far below).
fn faults_per_update(agent: &mut Agent, b: &Batch) -> i64 {
    for _ in 0..2 {
        agent.update(b);
    }
    (0..5)
        .map(|_| {
            let before = minor_faults();
            agent.update(b);
            minor_faults() - before
        })
        .min()
        .unwrap_or(i64::MAX)
}

#[test]
fn an_update_reuses_the_pages_of_the_last_ones_tensors() {
    if std::env::var("GLIBC_TUNABLES").is_ok_and(|t| t.contains("glibc.malloc.")) {
        return; // the user's settings are kept (the unit test of `heap` covers that choice)
    }
    tch::set_num_threads(1);
    // The pixel learning test's sizes: 16 conv channels, hidden 128, batch 128, 32x32 pixels.
    let cfg = {
        let mut c = Config::preset("dmc-medium").unwrap();
        c.method.encoder_channels = 16;
        c.method.hidden_dim = 128;
        c.method.batch_size = 128;
        c
    };
    let mut agent = Agent::new(&cfg, ObsSpec::pixels(9, 32, 32), 2, Device::Cpu, 1).unwrap();
    let b = batch(128);
    let default = faults_per_update(&mut agent, &b);
    assert_eq!(keep_freed_memory(), HeapTuning::Set);
    let kept = faults_per_update(&mut agent, &b);
    eprintln!(
        "minor faults per update: {default} with glibc's defaults, {kept} with the thresholds set"
    );
    // What `keep_freed_memory` guarantees: once the heap holds an update's tensors, the next
    // update takes its pages from it. 1000 faults are 4 MB of pages, a tenth of the tensors of one
    // such update. glibc's defaults are not asserted on: some kernels and glibc builds keep the
    // pages without the thresholds (0 faults with the defaults on kernel 7.3), others fault
    // thousands in again each update (6881 on the machine of 2026-12-20).
    assert!(
        kept < KEPT_HEAP_FAULTS,
        "with the thresholds set an update faults {kept} pages in (at most {KEPT_HEAP_FAULTS} \
         expected); glibc's defaults gave {default}"
    );
}

/// The most minor faults an update may take once the heap keeps its freed tensors.
const KEPT_HEAP_FAULTS: i64 = 1000;
