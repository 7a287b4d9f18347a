//! What a run leaves behind: `config.toml` (the resolved config), `run.json` (task and options),
//! `metrics.jsonl` (one JSON row per train episode and per evaluation), `checkpoints/latest` and
//! `checkpoints/best`, `eval.gif` and `curves.png`.
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::io::Write;
use std::path::{Path, PathBuf};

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
    pub version: String,
}

pub struct RunDir {
    pub path: PathBuf,
    metrics: std::fs::File,
}

impl RunDir {
    /// Creates (or reopens) the directory and checks that it can be written, before training.
    pub fn open(path: &Path) -> Result<Self> {
        std::fs::create_dir_all(path.join("checkpoints"))
            .with_context(|| format!("cannot create run directory {}", path.display()))?;
        let probe = path.join(".write-test");
        std::fs::write(&probe, b"ok")
            .with_context(|| format!("run directory {} is not writable", path.display()))?;
        let _ = std::fs::remove_file(probe);
        let metrics = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path.join("metrics.jsonl"))
            .with_context(|| format!("cannot open {}/metrics.jsonl", path.display()))?;
        Ok(RunDir {
            path: path.to_path_buf(),
            metrics,
        })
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

    /// Appends one row and flushes it, so a crash loses no written row.
    pub fn log(&mut self, row: &Value) -> Result<()> {
        writeln!(self.metrics, "{row}")?;
        self.metrics.flush()?;
        Ok(())
    }

    pub fn save_info(&self, info: &RunInfo, config: &cp3er_agent::Config) -> Result<()> {
        write_atomic(
            &self.path.join("run.json"),
            serde_json::to_string_pretty(info)?.as_bytes(),
        )?;
        write_atomic(&self.path.join("config.toml"), config.to_toml().as_bytes())
    }

    pub fn load_info(path: &Path) -> Result<(RunInfo, cp3er_agent::Config)> {
        let info_path = path.join("run.json");
        let text = std::fs::read_to_string(&info_path).with_context(|| {
            format!("--resume: {} is not a cp3er run directory", path.display())
        })?;
        let info: RunInfo = serde_json::from_str(&text)
            .with_context(|| format!("reading {}", info_path.display()))?;
        let config = cp3er_agent::Config::from_file(path.join("config.toml"))?;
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
