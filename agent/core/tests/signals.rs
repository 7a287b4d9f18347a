//! `signals::route_stop_signals`: SIGTERM sent many times to a process whose main thread runs
//! float32 products on oneDNN sets the stop flag and leaves the heap whole, and before the flag
//! is asked for a stop signal ends the process by that signal.
//!
//! Its own main (harness = false): the signals are routed before any thread exists. The same
//! barrage with a plain handler (`--unrouted`, run by hand) is what the routing prevents: on the
//! 2-core AMD EPYC of 2026-12-25 it aborted with glibc's heap messages (docs/benchmarks.md, "Stop
//! signals and oneDNN").
use std::os::unix::process::ExitStatusExt;
use std::process::Command;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use cp3er_agent::matmul::{onednn_fp32_matmul, MatmulKernels};
use cp3er_agent::signals::{route_stop_signals, stop_flag};
use tch::{Device, Kind, Tensor};

/// How long the barrage sends signals, one every 50 microseconds or as often as it is scheduled.
const BARRAGE: Duration = Duration::from_secs(4);

static HANDLED: AtomicUsize = AtomicUsize::new(0);

extern "C" fn count(_: libc::c_int) {
    HANDLED.fetch_add(1, Ordering::SeqCst);
}

/// Float32 products on this thread (and heap churn beside them) while another thread sends the
/// process SIGTERM; returns the products' largest error against float64, how many ran, and how
/// many signals were sent.
fn barrage() -> (f64, usize, usize) {
    let x = Tensor::randn([128, 128], (Kind::Double, Device::Cpu));
    let w = Tensor::randn([128, 128], (Kind::Double, Device::Cpu));
    let want = x.mm(&w);
    let (x32, w32) = (x.to_kind(Kind::Float), w.to_kind(Kind::Float));
    let done = AtomicBool::new(false);
    std::thread::scope(|s| {
        let sender = s.spawn(|| {
            let (started, mut sent) = (Instant::now(), 0);
            while started.elapsed() < BARRAGE {
                // SAFETY: sends a signal to this process.
                unsafe { libc::kill(libc::getpid(), libc::SIGTERM) };
                sent += 1;
                std::thread::sleep(Duration::from_micros(50));
            }
            done.store(true, Ordering::SeqCst);
            sent
        });
        let (mut worst, mut n) = (0.0f64, 0);
        while !done.load(Ordering::SeqCst) {
            let got = x32.mm(&w32).to_kind(Kind::Double);
            let churn: Vec<Vec<u8>> = (1..64).map(|k| vec![k as u8; k * 1000]).collect();
            drop(churn);
            worst = worst.max((got - &want).abs().max().double_value(&[]));
            n += 1;
        }
        (worst, n, sender.join().expect("the sender thread"))
    })
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.iter().any(|a| a == "--default-child") {
        // Routed, the flag never asked for: SIGTERM must end the process as by default.
        route_stop_signals().expect("routing the stop signals");
        // SAFETY: sends a signal to this process.
        unsafe { libc::kill(libc::getpid(), libc::SIGTERM) };
        std::thread::sleep(Duration::from_secs(10));
        std::process::exit(0);
    }
    let unrouted = args.iter().any(|a| a == "--unrouted");
    if unrouted {
        // SAFETY: installs a handler that only adds to an atomic counter.
        unsafe { libc::signal(libc::SIGTERM, count as extern "C" fn(libc::c_int) as usize) };
    } else {
        route_stop_signals().expect("routing the stop signals");
    }
    tch::set_num_threads(1);
    let kernels = onednn_fp32_matmul();
    println!("float32 products on {kernels:?}");
    let stop = if unrouted {
        None
    } else {
        Some(stop_flag().expect("the stop flag"))
    };
    let started = Instant::now();
    let (worst, n, sent) = barrage();
    println!(
        "{sent} SIGTERMs over {n} products in {:.1} s; largest error {worst:.1e}; handled \
         by a handler: {}",
        started.elapsed().as_secs_f64(),
        HANDLED.load(Ordering::SeqCst)
    );
    let mut failed = Vec::new();
    if let Some(stop) = stop {
        // The signal thread may not have run yet on a loaded machine: it has 10 s more.
        let deadline = Instant::now() + Duration::from_secs(10);
        while !stop.load(Ordering::SeqCst) && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(10));
        }
        if !stop.load(Ordering::SeqCst) {
            failed.push("the stop flag was not set by SIGTERM".to_string());
        }
    }
    if worst.is_nan() || worst >= 1e-3 {
        failed.push(format!(
            "float32 products off by {worst:.1e} after the barrage"
        ));
    }
    if matches!(kernels, MatmulKernels::Default(_)) {
        println!("(oneDNN not used here: the routing is checked, not the kernel's window)");
    }
    // The default action before the flag is asked for.
    let me = std::env::current_exe().expect("this test's path");
    let child = Command::new(me)
        .arg("--default-child")
        .status()
        .expect("starting the child");
    if child.signal() != Some(libc::SIGTERM) {
        failed.push(format!(
            "a routed SIGTERM without the flag gave {child:?}, not death by SIGTERM"
        ));
    }
    if failed.is_empty() {
        println!("test signals ... ok");
    } else {
        for f in &failed {
            eprintln!("FAILED: {f}");
        }
        std::process::exit(1);
    }
}
