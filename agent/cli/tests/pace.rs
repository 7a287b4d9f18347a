//! The `cp3er` binary's training loop against a real env server behind two links, one fast and
//! one slow: the loop acts for whichever server has replied, meets the frame budget exactly,
//! and does the updates its transitions owe.
use cp3er_fleet_testing::proxy::DelayProxy;
use cp3er_fleet_testing::server::start_server;
use cp3er_fleet_testing::test_runtime;
use serde_json::Value;
use std::process::Command;
use std::time::{Duration, Instant};

#[test]
fn a_slow_server_does_not_pace_the_fast_one() {
    // Two sessions on one real server: one direct (through a proxy that only counts), one
    // behind a link with 200 ms latency. A loop that waited for every server's reply before
    // acting again would take the same number of steps on both, at the slow one's pace.
    let server = start_server(false, &[]);
    let proxy_rt = test_runtime();
    let fast = DelayProxy::start(&proxy_rt, server.addr.clone(), Duration::ZERO);
    let slow = DelayProxy::start(&proxy_rt, server.addr.clone(), Duration::from_millis(200));
    let dir = std::env::temp_dir().join(format!("cp3er-pace-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let frames: u64 = 2400;
    let (fast0, slow0) = (fast.bytes(), slow.bytes());
    let t = Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_cp3er"))
        .args(["train", "--task", "dmc/cartpole_swingup", "--obs", "state"])
        .args([
            "--preset",
            "tiny",
            "--envs-per-server",
            "2",
            "--device",
            "cpu",
        ])
        .args(["--frames", &frames.to_string(), "--set", "eval_episodes=0"])
        .args(["--servers", &format!("{},{}", fast.addr, slow.addr)])
        .args(["--call-timeout", "20", "--server-timeout", "30"])
        .arg("--out")
        .arg(&dir)
        .output()
        .expect("cp3er train runs");
    assert!(
        out.status.success(),
        "cp3er train failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let took = t.elapsed().as_secs_f64();
    let (f, sl) = (fast.bytes() - fast0, slow.bytes() - slow0);
    // Over the run (several seconds: the slow link alone takes 200 ms a step), the fast
    // server took more of the steps: bytes of its replies, opening included, which is the
    // same for both. In lockstep the ratio is 1; with the loop acting for whichever server
    // replied it is about 5 on an idle machine. A ratio, not a wall-time bound, so a loaded
    // machine (which slows both) does not fail it.
    assert!(
        f as f64 >= 1.5 * sl as f64,
        "fast server sent {f} bytes, slow one {sl} in {took:.1} s: paced by the slow one"
    );
    let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    let rows: Vec<Value> = text
        .lines()
        .filter_map(|r| serde_json::from_str::<Value>(r).ok())
        .collect();
    let last = rows.iter().filter_map(|r| r["frame"].as_u64()).max();
    // The budget is met exactly (a multiple of a step's 4 frames): no step is sent that the
    // budget does not need, none is left in flight.
    assert_eq!(last, Some(frames), "{text}");
    // Acting between updates does not skip updates: every transition past the gates owes
    // its 1 / update_every_steps (the loop ends with at most a few transitions' worth
    // undone, as a loop that waits for every server would).
    let train: Vec<&Value> = rows.iter().filter(|r| r["kind"] == "train").collect();
    let done: u64 = train
        .iter()
        .filter_map(|r| r["updates_in_row"].as_u64())
        .sum::<u64>()
        + train
            .last()
            .and_then(|r| r["skipped_updates"].as_u64())
            .unwrap_or(0);
    let steps = train.last().and_then(|r| r["step"].as_u64()).unwrap_or(0);
    let cfg = cp3er_agent::Config::preset("tiny").unwrap();
    let gate =
        cfg.schedule.seed_frames / cfg.schedule.action_repeat + 4 * cfg.method.nstep as u64 + 4;
    let owed = steps.saturating_sub(gate) / cfg.schedule.update_every_steps;
    assert!(
        done + 10 >= owed && done <= owed + 10,
        "{done} updates for {steps} agent steps: {owed} owed"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
