//! `cp3er status`: where each run directory under the given paths stands: its frames against
//! its budget, its last evaluation, its recent frame rate and the time it has left, and whether
//! it is training, finished, or stopped (and from which checkpoint `train --resume` goes on).
use crate::rundir::{read_metrics, RunDir};
use anyhow::{bail, Result};
use serde_json::Value;
use std::path::{Path, PathBuf};

/// How deep below a given path run directories are looked for.
const MAX_DEPTH: usize = 6;
/// The window of the recent frame rate, in seconds of the run's clock.
const RATE_WINDOW_S: f64 = 600.0;

/// Where one run stands.
#[derive(Debug, PartialEq)]
pub struct Status {
    pub path: PathBuf,
    pub task: String,
    pub algo: String,
    pub seed: u64,
    pub preset: String,
    /// The last frame its metrics.jsonl has.
    pub frame: u64,
    /// Its config's `num_train_frames`.
    pub budget: u64,
    /// (frame, mean return) of its last evaluation.
    pub last_eval: Option<(u64, f64)>,
    /// Frames per second over the last `RATE_WINDOW_S` of its clock (since its last resume).
    pub rate: Option<f64>,
    pub state: State,
}

#[derive(Debug, PartialEq)]
pub enum State {
    /// A live `cp3er train` holds its lock (the pid in `lock`).
    Training(u32),
    /// Its frames reached the budget.
    Finished,
    /// Neither: cut off; `latest` is the frame of checkpoints/latest, where a resume goes on.
    Stopped { latest: Option<u64> },
}

/// Every run directory (one with a run.json) at or below `paths`, sorted; an error names a path
/// that is missing or holds none.
pub fn find_runs(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    fn walk(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) {
        if dir.join("run.json").is_file() {
            out.push(dir.to_path_buf());
            return;
        }
        if depth == 0 {
            return;
        }
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries.flatten() {
            if e.file_type().is_ok_and(|t| t.is_dir()) {
                walk(&e.path(), depth - 1, out);
            }
        }
    }
    let mut out = Vec::new();
    for p in paths {
        if !p.is_dir() {
            bail!("{} is not a directory", p.display());
        }
        let before = out.len();
        walk(p, MAX_DEPTH, &mut out);
        if out.len() == before {
            bail!(
                "no run directories (a folder with the run.json that `cp3er train` writes) at or \
                 below {}",
                p.display()
            );
        }
    }
    out.sort();
    out.dedup();
    Ok(out)
}

/// The pid in a run's `lock` file when that process is alive and is a cp3er (a pid left by a
/// killed run, or reused since by another program, does not count).
fn live_holder(run: &Path) -> Option<u32> {
    let pid: u32 = std::fs::read_to_string(run.join("lock"))
        .ok()?
        .trim()
        .parse()
        .ok()?;
    let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
    String::from_utf8_lossy(&cmdline)
        .contains("cp3er")
        .then_some(pid)
}

/// Frames per second over the last `window` seconds of the run's clock, within the rows since
/// its last resume (where `wall_time` starts again).
fn recent_rate(rows: &[Value], window: f64) -> Option<f64> {
    let at = |r: &Value| Some((r.get("frame")?.as_u64()?, r.get("wall_time")?.as_f64()?));
    let timed: Vec<(u64, f64)> = rows.iter().filter_map(at).collect();
    let &(f1, t1) = timed.last()?;
    let mut start = (f1, t1);
    for &(f, t) in timed.iter().rev().skip(1) {
        if t > start.1 || t1 - t > window {
            break;
        }
        start = (f, t);
    }
    let (dt, df) = (t1 - start.1, f1.saturating_sub(start.0));
    (dt > 0.0 && df > 0).then(|| df as f64 / dt)
}

/// Reads where the run in `run` stands.
pub fn status(run: &Path) -> Result<Status> {
    let (info, cfg) = RunDir::load_info(run)?;
    let rows = if run.join("metrics.jsonl").exists() {
        read_metrics(run)?
    } else {
        Vec::new()
    };
    let frame = rows
        .iter()
        .filter_map(|r| r.get("frame").and_then(Value::as_u64))
        .max()
        .unwrap_or(0);
    let last_eval = rows
        .iter()
        .rev()
        .filter(|r| r.get("kind").and_then(Value::as_str) == Some("eval"))
        .find_map(|r| {
            Some((
                r.get("frame")?.as_u64()?,
                r.get("episode_return")?.as_f64()?,
            ))
        });
    let budget = cfg.schedule.num_train_frames;
    let state = if let Some(pid) = live_holder(run) {
        State::Training(pid)
    } else if frame >= budget {
        State::Finished
    } else {
        let latest = run.join("checkpoints/latest.safetensors");
        State::Stopped {
            latest: latest
                .is_file()
                .then(|| RunDir::checkpoint_frame(&latest).ok())
                .flatten(),
        }
    };
    Ok(Status {
        path: run.to_path_buf(),
        task: info.task,
        algo: format!("{:?}", cfg.algo).to_lowercase(),
        seed: info.seed,
        preset: format!("{} v{}", cfg.name, cfg.preset_version),
        frame,
        budget,
        last_eval,
        rate: recent_rate(&rows, RATE_WINDOW_S),
        state,
    })
}

/// 123456 frames as "123.5K".
fn frames(n: u64) -> String {
    match n {
        0..=999 => n.to_string(),
        1000..=999_999 => format!("{:.1}K", n as f64 / 1e3),
        _ => format!("{:.2}M", n as f64 / 1e6),
    }
}

/// Seconds as "1h05m", "12m", "40s".
fn duration(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    match s {
        0..=59 => format!("{s}s"),
        60..=3599 => format!("{}m", s / 60),
        _ => format!("{}h{:02}m", s / 3600, (s % 3600) / 60),
    }
}

/// One table row per run.
pub fn table(runs: &[Status]) -> String {
    let head = [
        "run",
        "task",
        "algo",
        "seed",
        "preset",
        "frames",
        "last eval",
        "frames/s",
        "left",
        "state",
    ];
    let mut rows: Vec<Vec<String>> = vec![head.iter().map(|s| s.to_string()).collect()];
    for s in runs {
        let left = match (&s.state, s.rate) {
            (State::Training(_), Some(r)) => duration(s.budget.saturating_sub(s.frame) as f64 / r),
            _ => "-".into(),
        };
        let state = match &s.state {
            State::Training(pid) => format!("training (pid {pid})"),
            State::Finished => "finished".into(),
            State::Stopped { latest: Some(f) } => {
                format!("stopped; `train --resume` goes on from {}", frames(*f))
            }
            State::Stopped { latest: None } => "stopped; no checkpoint to resume".into(),
        };
        rows.push(vec![
            s.path.display().to_string(),
            s.task.clone(),
            s.algo.clone(),
            s.seed.to_string(),
            s.preset.clone(),
            format!("{} / {}", frames(s.frame), frames(s.budget)),
            s.last_eval
                .map_or("-".into(), |(f, r)| format!("{r:.1} at {}", frames(f))),
            s.rate.map_or("-".into(), |r| format!("{r:.1}")),
            left,
            state,
        ]);
    }
    let widths: Vec<usize> = (0..head.len())
        .map(|c| rows.iter().map(|r| r[c].chars().count()).max().unwrap_or(0))
        .collect();
    let mut out = String::new();
    for r in &rows {
        let cells: Vec<String> = r
            .iter()
            .zip(&widths)
            .map(|(c, w)| format!("{c:<w$}"))
            .collect();
        out.push_str(cells.join("  ").trim_end());
        out.push('\n');
    }
    out
}

pub fn run_cmd(a: &crate::StatusArgs) -> Result<()> {
    let runs = find_runs(&a.paths)?;
    let mut statuses = Vec::new();
    for r in &runs {
        match status(r) {
            Ok(s) => statuses.push(s),
            Err(e) => eprintln!("{}: {e:#}", r.display()),
        }
    }
    print!("{}", table(&statuses));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run_dir(name: &str, budget: u64, rows: &[&str]) -> PathBuf {
        let d = std::env::temp_dir()
            .join(format!("cp3er-status-{}", std::process::id()))
            .join(name);
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(d.join("checkpoints")).expect("mkdir");
        let info = r#"{"task": "dmc/cartpole_balance", "seed": 2, "obs": "state", "image_size": 84,
            "envs_per_server": 1, "servers": "", "version": "0.1.0"}"#;
        std::fs::write(d.join("run.json"), info).expect("run.json");
        let mut cfg = cp3er_agent::Config::preset("tiny").expect("preset");
        cfg.schedule.num_train_frames = budget;
        let file = crate::run_config::RunConfig {
            agent: cfg,
            render: crate::run_config::Render {
                image_size: 84,
                render_quality: Default::default(),
            },
        };
        std::fs::write(d.join("config.toml"), file.to_toml()).expect("config.toml");
        std::fs::write(d.join("metrics.jsonl"), rows.join("\n") + "\n").expect("metrics");
        d
    }

    const ROWS: [&str; 4] = [
        r#"{"kind": "train", "frame": 1000, "wall_time": 10.0}"#,
        r#"{"kind": "eval", "frame": 2000, "episode_return": 12.5, "wall_time": 20.0}"#,
        r#"{"kind": "train", "frame": 3000, "wall_time": 30.0}"#,
        r#"{"kind": "train", "frame": 4000, "wall_time": 50.0}"#,
    ];

    #[test]
    fn a_run_at_its_budget_is_finished_with_its_last_eval_and_rate() {
        let d = run_dir("finished", 4000, &ROWS);
        let s = status(&d).expect("status");
        assert_eq!(s.state, State::Finished);
        assert_eq!((s.frame, s.budget, s.seed), (4000, 4000, 2));
        assert_eq!(s.last_eval, Some((2000, 12.5)));
        // (4000 - 1000) frames over 40 s of its clock.
        assert_eq!(s.rate, Some(75.0));
        assert_eq!(s.algo, "cp3er");
    }

    #[test]
    fn a_cut_off_run_says_whether_a_checkpoint_can_resume_it() {
        let d = run_dir("stopped", 10_000, &ROWS);
        assert_eq!(
            status(&d).expect("status").state,
            State::Stopped { latest: None }
        );
        // A lock file left by a dead process (pid far above any pid_max) does not count as live.
        std::fs::write(d.join("lock"), "4294967295\n").expect("lock");
        assert_eq!(
            status(&d).expect("status").state,
            State::Stopped { latest: None }
        );
        // A live cp3er (this test binary, cp3er-<hash>) holding it: training, with a time left.
        let me = std::process::id();
        std::fs::write(d.join("lock"), format!("{me}\n")).expect("lock");
        let s = status(&d).expect("status");
        assert_eq!(s.state, State::Training(me));
        // 6000 frames to go at 75 frames/s: 80 s.
        let t = table(&[s]);
        assert!(t.contains(&format!("1m    training (pid {me})")), "{t}");
    }

    #[test]
    fn frames_and_durations_read_as_people_write_them() {
        assert_eq!(
            [frames(999), frames(123_456), frames(2_500_000)],
            ["999", "123.5K", "2.50M"]
        );
        assert_eq!(
            [duration(40.0), duration(725.0), duration(3900.0)],
            ["40s", "12m", "1h05m"]
        );
    }

    #[test]
    fn the_rate_restarts_at_a_resume_and_keeps_to_its_window() {
        let rows = |r: &[(u64, f64)]| -> Vec<Value> {
            r.iter()
                .map(|(f, t)| serde_json::json!({"frame": f, "wall_time": t}))
                .collect()
        };
        // The clock starts again at the resume (2500 frames): (3500 - 2500) / (15 - 5).
        let resumed = rows(&[(1000, 100.0), (2000, 200.0), (2500, 5.0), (3500, 15.0)]);
        assert_eq!(recent_rate(&resumed, 600.0), Some(100.0));
        // Only the rows within 600 s of the last one: (2000 - 1000) / (1000 - 900).
        let long = rows(&[(0, 0.0), (1000, 900.0), (2000, 1000.0)]);
        assert_eq!(recent_rate(&long, 600.0), Some(10.0));
    }

    #[test]
    fn runs_are_found_below_a_folder_and_a_folder_without_any_is_an_error() {
        let a = run_dir("found/task/a", 4000, &ROWS);
        let b = run_dir("found/task/b", 4000, &ROWS);
        let root = a
            .parent()
            .and_then(Path::parent)
            .expect("root")
            .to_path_buf();
        assert_eq!(
            find_runs(std::slice::from_ref(&root)).expect("runs"),
            vec![a.clone(), b]
        );
        let empty = root.join("empty");
        std::fs::create_dir_all(&empty).expect("mkdir");
        let e = find_runs(&[empty]).expect_err("no runs").to_string();
        assert!(e.contains("no run directories"), "{e}");
        let table = table(&[status(&a).expect("status")]);
        assert!(
            table.contains("4.0K / 4.0K") && table.contains("12.5 at 2.0K"),
            "{table}"
        );
        assert!(
            table.lines().next().is_some_and(|l| l.starts_with("run ")),
            "{table}"
        );
    }
}
