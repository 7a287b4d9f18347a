//! What a run leaves behind: `config.toml` (the resolved config), `run.json` (task and options),
//! `metrics.jsonl` (one JSON row per train episode and per evaluation), `checkpoints/latest` and
//! `checkpoints/best`, `eval.gif` and `curves.png`, TensorBoard event files
//! (`events.out.tfevents.*`, the scalars of metrics.jsonl) and `lock` (the pid of the
//! `cp3er train` writing the directory; a second writer is refused while it lives).
use crate::tensorboard::EventWriter;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::io::{Read, Seek, Write};
use std::os::unix::io::AsRawFd;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, Weak};

/// The options of a run that are not agent hyperparameters; saved so `--resume` reuses them.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunInfo {
    pub task: String,
    pub seed: u64,
    pub obs: crate::ObsChoice,
    pub image_size: u32,
    pub envs_per_server: u32,
    pub servers: String,
    #[serde(default)]
    pub save_replay: bool,
    /// How the servers draw the frames (runs from before the option: suite).
    #[serde(default)]
    pub render_quality: crate::RenderChoice,
    /// The preset the config started from (config.toml's `name`; runs from before the field:
    /// empty, and config.toml names it).
    #[serde(default)]
    pub preset: String,
    /// Its version (config.toml's `preset_version`; runs from before the field: 1, which all of
    /// them were).
    #[serde(default = "first_version")]
    pub preset_version: u32,
    pub version: String,
}

/// The preset version of a run.json from before the field.
fn first_version() -> u32 {
    1
}

pub struct RunDir {
    pub path: PathBuf,
    metrics: std::fs::File,
    /// The TensorBoard mirror of metrics.jsonl; None once writing it failed (training goes on).
    events: Option<EventWriter>,
    _lock: Arc<RunLock>,
}

/// This process's exclusive `flock` on a run directory's `lock` file. The kernel releases it
/// when the process dies, however it dies, so a stale file never blocks; the file itself is
/// never deleted (deleting a lock file races with a process about to lock it).
struct RunLock {
    dir: PathBuf,
    file: std::fs::File,
}

/// The run directories this process holds, so that opening one again (as a resume does after
/// truncating metrics.jsonl) shares the lock instead of deadlocking on itself.
static HELD: Mutex<Vec<Weak<RunLock>>> = Mutex::new(Vec::new());

impl RunLock {
    fn acquire(dir: &Path) -> Result<Arc<RunLock>> {
        let dir = dir
            .canonicalize()
            .with_context(|| format!("resolving {}", dir.display()))?;
        let mut held = HELD.lock().unwrap_or_else(|e| e.into_inner());
        held.retain(|w| w.strong_count() > 0);
        if let Some(l) = held.iter().filter_map(Weak::upgrade).find(|l| l.dir == dir) {
            return Ok(l);
        }
        let path = dir.join("lock");
        // Opened without truncating: the holder's pid stays readable until we hold the lock.
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        // SAFETY: flock on a descriptor this function owns.
        if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            let e = std::io::Error::last_os_error();
            if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
                let mut text = String::new();
                let _ = file.read_to_string(&mut text);
                let pid = text.trim();
                let pid = if pid.is_empty() { "unknown" } else { pid };
                bail!(
                    "run directory {} is in use by another cp3er train (pid {pid}, which holds \
                     {}): two writers would mix their checkpoints and metrics. Wait for it to \
                     finish or stop it (kill -TERM {pid} checkpoints and exits), or pass another \
                     --out",
                    dir.display(),
                    path.display()
                );
            }
            return Err(e).with_context(|| format!("cannot lock {}", path.display()));
        }
        file.set_len(0)?;
        file.rewind()?;
        writeln!(file, "{}", std::process::id())?;
        file.flush()?;
        let l = Arc::new(RunLock { dir, file });
        held.push(Arc::downgrade(&l));
        Ok(l)
    }
}

impl Drop for RunLock {
    fn drop(&mut self) {
        // Clear our pid before the lock goes (closing the descriptor releases it).
        let _ = self.file.set_len(0);
    }
}

impl RunDir {
    /// Creates (or reopens) the directory, checks that it can be written, locks it against
    /// other `cp3er train` processes (an error names the holder's pid) and rewrites its
    /// TensorBoard event file from metrics.jsonl. Opening it again in the same process shares
    /// the lock.
    pub fn open(path: &Path) -> Result<Self> {
        std::fs::create_dir_all(path.join("checkpoints"))
            .with_context(|| format!("cannot create run directory {}", path.display()))?;
        let probe = path.join(".write-test");
        std::fs::write(&probe, b"ok")
            .with_context(|| format!("run directory {} is not writable", path.display()))?;
        let _ = std::fs::remove_file(probe);
        let lock = RunLock::acquire(path)?;
        let metrics_path = path.join("metrics.jsonl");
        let metrics = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&metrics_path)
            .with_context(|| format!("cannot open {}/metrics.jsonl", path.display()))?;
        let events = Self::open_events(path, &metrics_path);
        Ok(RunDir {
            path: path.to_path_buf(),
            metrics,
            events,
            _lock: lock,
        })
    }

    /// The TensorBoard mirror, rebuilt from metrics.jsonl (its rows stamped back from the file's
    /// mtime). A failure costs the mirror, never the run.
    fn open_events(path: &Path, metrics_path: &Path) -> Option<EventWriter> {
        let rows = if std::fs::metadata(metrics_path).is_ok_and(|m| m.len() > 0) {
            match read_metrics(path) {
                Ok(r) => r,
                Err(e) => {
                    tracing::warn!("TensorBoard events rebuilt without the old rows: {e:#}");
                    vec![]
                }
            }
        } else {
            vec![]
        };
        let anchor = std::fs::metadata(metrics_path)
            .and_then(|m| m.modified())
            .ok()
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
            .map(|d| d.as_secs_f64())
            .unwrap_or(0.0);
        match crate::tensorboard::rewrite(path, &rows, anchor) {
            Ok(w) => Some(w),
            Err(e) => {
                tracing::warn!(
                    "no TensorBoard events in {} (metrics.jsonl is written as usual): {e}",
                    path.display()
                );
                None
            }
        }
    }

    pub fn latest(&self) -> PathBuf {
        self.path.join("checkpoints/latest.safetensors")
    }
    pub fn best(&self) -> PathBuf {
        self.path.join("checkpoints/best.safetensors")
    }
    pub fn replay(&self) -> PathBuf {
        self.path.join("checkpoints/replay.bin")
    }

    /// Appends one row and flushes it, so a crash loses no written row; then mirrors its
    /// numeric fields to the TensorBoard event file (flushed with every row too: rows come at
    /// episode ends, evaluations and every 30 s at most). metrics.jsonl is written first and
    /// does not depend on the mirror: an error there only disables the mirror.
    pub fn log(&mut self, row: &Value) -> Result<()> {
        writeln!(self.metrics, "{row}")?;
        self.metrics.flush()?;
        if let Some(w) = &mut self.events {
            if let Err(e) = w.write_row_now(row).and_then(|()| w.flush()) {
                tracing::warn!(
                    "TensorBoard events {} no longer written: {e}",
                    w.path.display()
                );
                self.events = None;
            }
        }
        Ok(())
    }

    /// The frame a checkpoint was written at (its `counters.frame`), read from the safetensors
    /// header only, without loading the tensors: a resumed run mixes it into its env seeds.
    pub fn checkpoint_frame(checkpoint: &Path) -> Result<u64> {
        let ctx = || format!("--resume: reading the header of {}", checkpoint.display());
        let mut f = std::fs::File::open(checkpoint).with_context(ctx)?;
        let mut n = [0u8; 8];
        f.read_exact(&mut n).with_context(ctx)?;
        let n = u64::from_le_bytes(n);
        if n > 100 << 20 {
            bail!("{}: header of {n} bytes; not a checkpoint", ctx());
        }
        let mut header = vec![0u8; n as usize];
        f.read_exact(&mut header).with_context(ctx)?;
        let header: Value = serde_json::from_slice(&header).with_context(ctx)?;
        let extra: Value = header
            .pointer("/__metadata__/extra")
            .and_then(Value::as_str)
            .map(serde_json::from_str)
            .transpose()
            .with_context(ctx)?
            .unwrap_or_default();
        extra
            .pointer("/counters/frame")
            .and_then(Value::as_u64)
            .ok_or_else(|| anyhow::anyhow!("{}: no counters.frame in its metadata", ctx()))
    }

    pub fn save_info(&self, info: &RunInfo, config: &cp3er_agent::Config) -> Result<()> {
        write_atomic(
            &self.path.join("run.json"),
            serde_json::to_string_pretty(info)?.as_bytes(),
        )?;
        // config.toml: the agent's config and the render settings the sessions asked for.
        let file = crate::run_config::RunConfig {
            agent: config.clone(),
            render: crate::run_config::Render {
                image_size: info.image_size,
                render_quality: info.render_quality,
            },
        };
        write_atomic(&self.path.join("config.toml"), file.to_toml().as_bytes())
    }

    pub fn load_info(path: &Path) -> Result<(RunInfo, cp3er_agent::Config)> {
        let info_path = path.join("run.json");
        let text = std::fs::read_to_string(&info_path).with_context(|| {
            format!("--resume: {} is not a cp3er run directory", path.display())
        })?;
        let info: RunInfo = serde_json::from_str(&text)
            .with_context(|| format!("reading {}", info_path.display()))?;
        let config = crate::run_config::RunConfig::from_file(&path.join("config.toml"))?.agent;
        Ok((info, config))
    }

    /// Drops metric rows written after the checkpoint a resumed run continues from.
    pub fn truncate_after(path: &Path, frame: u64) -> Result<()> {
        let file = path.join("metrics.jsonl");
        let Ok(text) = std::fs::read_to_string(&file) else {
            return Ok(());
        };
        let kept: Vec<&str> = text
            .lines()
            .filter(|l| {
                serde_json::from_str::<Value>(l)
                    .ok()
                    .and_then(|v| v.get("frame").and_then(Value::as_u64))
                    .is_some_and(|f| f <= frame)
            })
            .collect();
        let mut out = kept.join("\n");
        if !out.is_empty() {
            out.push('\n');
        }
        write_atomic(&file, out.as_bytes())
    }
}

/// Writes a file so that a crash leaves either the old or the new content: temp file, fsync,
/// rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    {
        let mut f =
            std::fs::File::create(&tmp).with_context(|| format!("writing {}", tmp.display()))?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
    Ok(())
}

/// Reads every row of a run's metrics.jsonl.
pub fn read_metrics(run: &Path) -> Result<Vec<Value>> {
    let file = run.join("metrics.jsonl");
    let text =
        std::fs::read_to_string(&file).with_context(|| format!("reading {}", file.display()))?;
    let mut rows = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        match serde_json::from_str(line) {
            Ok(v) => rows.push(v),
            Err(e) => bail!("{}:{}: not JSON: {e}", file.display(), i + 1),
        }
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::BufRead;
    use std::process::{Command, Stdio};

    fn temp_dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("cp3er-rundir-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    /// Not a test on its own: the child process of the test below, which holds the run
    /// directory in $CP3ER_TEST_HOLD until its stdin closes (60 s at most).
    #[test]
    #[ignore = "the helper process of a_second_writer_is_refused_..., started by it"]
    fn lock_holder_child() {
        let Some(dir) = std::env::var_os("CP3ER_TEST_HOLD") else {
            return;
        };
        let _run = RunDir::open(Path::new(&dir)).unwrap();
        println!("locked {}", std::process::id());
        std::io::stdout().flush().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut s = String::new();
            let _ = std::io::stdin().read_to_string(&mut s);
            let _ = tx.send(());
        });
        let _ = rx.recv_timeout(std::time::Duration::from_secs(60));
    }

    #[test]
    fn a_second_writer_is_refused_with_the_pid_and_a_dead_ones_lock_is_not_stale() {
        let dir = temp_dir("lock");
        let mut child = Command::new(std::env::current_exe().unwrap())
            .args([
                "--exact",
                "rundir::tests::lock_holder_child",
                "--ignored",
                "--nocapture",
            ])
            .env("CP3ER_TEST_HOLD", &dir)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
        while !line.starts_with("locked") {
            line.clear();
            assert!(out.read_line(&mut line).unwrap() > 0, "the child exited");
            assert!(
                std::time::Instant::now() < deadline,
                "the child did not lock"
            );
        }
        let pid = child.id();
        assert_eq!(line.trim(), format!("locked {pid}"));
        assert_eq!(
            std::fs::read_to_string(dir.join("lock")).unwrap().trim(),
            pid.to_string()
        );
        // A second writer (another process) is refused, with the holder's pid.
        let err = match RunDir::open(&dir) {
            Ok(_) => panic!("a second writer was let in"),
            Err(e) => format!("{e:#}"),
        };
        assert!(err.contains(&format!("pid {pid}")), "{err}");
        assert!(err.contains("in use"), "{err}");
        // The holder dies without cleaning up (SIGKILL): its lock file stays, and blocks nobody.
        child.kill().unwrap();
        child.wait().unwrap();
        assert_eq!(
            std::fs::read_to_string(dir.join("lock")).unwrap().trim(),
            pid.to_string()
        );
        let run = RunDir::open(&dir).expect("the dead holder's lock blocks");
        let me = std::process::id().to_string();
        assert_eq!(
            std::fs::read_to_string(dir.join("lock")).unwrap().trim(),
            me
        );
        // Opening it again in this process (a resume reopens after truncating) shares the lock.
        let again = RunDir::open(&dir).expect("reopening in the same process");
        drop(run);
        drop(again);
        assert_eq!(std::fs::read_to_string(dir.join("lock")).unwrap(), "");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn log_mirrors_rows_to_tensorboard_and_a_reopen_rebuilds_from_metrics() {
        let dir = temp_dir("tb");
        let mut run = RunDir::open(&dir).unwrap();
        for f in [100u64, 200, 300] {
            run.log(&serde_json::json!({"kind": "train", "frame": f, "episode_return": f as f64 / 10.0, "wall_time": f as f64}))
                .unwrap();
        }
        let events = |d: &Path| -> Vec<PathBuf> {
            std::fs::read_dir(d)
                .unwrap()
                .map(|e| e.unwrap().path())
                .filter(|p| {
                    p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(crate::tensorboard::is_ours)
                })
                .collect()
        };
        // Flushed with every row: readable while the run goes on.
        let files = events(&dir);
        assert_eq!(files.len(), 1);
        let got = crate::tensorboard::read_scalars(&files[0]).unwrap();
        assert_eq!(
            got.iter().filter(|g| g.0 == "train/episode_return").count(),
            3
        );
        drop(run);
        // A resume drops the rows past its checkpoint; the events follow metrics.jsonl.
        RunDir::truncate_after(&dir, 200).unwrap();
        let _run = RunDir::open(&dir).unwrap();
        let files = events(&dir);
        assert_eq!(files.len(), 1);
        let got = crate::tensorboard::read_scalars(&files[0]).unwrap();
        let steps: Vec<i64> = got
            .iter()
            .filter(|g| g.0 == "train/episode_return")
            .map(|g| g.1)
            .collect();
        assert_eq!(steps, vec![100, 200]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn checkpoint_frame_reads_the_counters_from_the_header() {
        let dir = temp_dir("ckpt");
        std::fs::create_dir_all(&dir).unwrap();
        let extra = serde_json::json!({"counters": {"frame": 12345}}).to_string();
        let header = serde_json::json!({"__metadata__": {"extra": extra}}).to_string();
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(header.as_bytes());
        let p = dir.join("latest.safetensors");
        std::fs::write(&p, &bytes).unwrap();
        assert_eq!(RunDir::checkpoint_frame(&p).unwrap(), 12345);
        std::fs::write(&p, b"\x05\0\0\0\0\0\0\0{}   ").unwrap();
        assert!(RunDir::checkpoint_frame(&p).is_err());
        assert!(RunDir::checkpoint_frame(&dir.join("missing")).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn run_json_records_the_preset_version_and_an_old_one_reads_as_v1() {
        let dir = temp_dir("info");
        std::fs::create_dir_all(&dir).unwrap();
        let run = RunDir::open(&dir).unwrap();
        let run_cfg = crate::run_config::RunConfig::preset("dmc-cpu").unwrap();
        let cfg = run_cfg.agent.clone();
        let info = RunInfo {
            task: "dmc/cartpole_balance".into(),
            seed: 1,
            obs: crate::ObsChoice::Pixels,
            image_size: run_cfg.render.image_size,
            envs_per_server: 1,
            servers: String::new(),
            save_replay: false,
            render_quality: run_cfg.render.render_quality,
            preset: cfg.name.clone(),
            preset_version: cfg.preset_version,
            version: "test".into(),
        };
        run.save_info(&info, &cfg).unwrap();
        let json: Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("run.json")).unwrap()).unwrap();
        assert_eq!(json["preset"], "dmc-cpu");
        assert_eq!(json["preset_version"], 3);
        let (back, c) = RunDir::load_info(&dir).unwrap();
        assert_eq!((back.preset_version, back.image_size), (3, 64));
        assert_eq!(c, cfg);
        // config.toml holds the render settings beside the agent's fields.
        let file = crate::run_config::RunConfig::from_file(&dir.join("config.toml")).unwrap();
        assert_eq!(file, run_cfg);
        // A run of v1 from before the fields: run.json and config.toml without them.
        std::fs::write(
            dir.join("run.json"),
            r#"{"task":"dmc/cartpole_balance","seed":1,"obs":"pixels","image_size":32,
                "envs_per_server":1,"servers":"","render_quality":"fast","version":"0.1.0"}"#,
        )
        .unwrap();
        std::fs::write(
            dir.join("config.toml"),
            "name = \"dmc-cpu\"\nhidden_dim = 128\n",
        )
        .unwrap();
        let (old, c) = RunDir::load_info(&dir).unwrap();
        assert_eq!((old.preset.as_str(), old.preset_version), ("", 1));
        assert_eq!(c.preset_version, 1);
        let file = crate::run_config::RunConfig::from_file(&dir.join("config.toml")).unwrap();
        assert_eq!(file.render.image_size, 32);
        drop(run);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
