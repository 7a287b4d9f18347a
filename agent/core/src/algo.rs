//! The interface the training loop drives (Algorithm 1's act and update, checkpoints), which
//! CP3ER ([`Agent`]) and the DrQ-v2 baseline ([`DrqV2`]) both implement.
use std::path::Path;
use tch::{Device, Tensor};

use crate::config::{Algo, Config};
use crate::drqv2::{self, DrqV2};
use crate::{Agent, Batch, Error, ObsSpec, Result, UpdateMetrics};

/// A learner on the shared encoder, replay and loop.
pub trait Algorithm {
    /// The config it was built from (`config().algo` says which algorithm it is).
    fn config(&self) -> &Config;
    /// The observation spec.
    fn obs_spec(&self) -> ObsSpec;
    /// The action dimension (actions are in [-1, 1]).
    fn action_dim(&self) -> usize;
    /// Tells the algorithm the loop's agent step (DrQ-v2's exploration schedule reads it).
    fn set_step(&mut self, step: u64);
    /// Actions for a batch of observations, f32 [B, action_dim] on the CPU; `eval` selects the
    /// evaluation behaviour (DrQ-v2: the mean action; CP3ER: the same one-step sample).
    fn act(&mut self, obs: &Tensor, eval: bool) -> Tensor;
    /// One update on a replay batch.
    fn update(&mut self, batch: &Batch) -> UpdateMetrics;
    /// Updates done so far.
    fn num_updates(&self) -> u64;
    /// True when too many updates in a row were skipped (the loop checkpoints and stops).
    fn should_stop(&self) -> bool;
    /// Writes a checkpoint with the caller's `extra` (the loop's counters).
    fn save(&self, path: &Path, extra: &serde_json::Value) -> Result<()>;
}

impl Algorithm for Agent {
    fn config(&self) -> &Config {
        Agent::config(self)
    }
    fn obs_spec(&self) -> ObsSpec {
        Agent::obs_spec(self)
    }
    fn action_dim(&self) -> usize {
        Agent::action_dim(self)
    }
    fn set_step(&mut self, _step: u64) {}
    fn act(&mut self, obs: &Tensor, eval: bool) -> Tensor {
        Agent::act(self, obs, eval)
    }
    fn update(&mut self, batch: &Batch) -> UpdateMetrics {
        Agent::update(self, batch)
    }
    fn num_updates(&self) -> u64 {
        Agent::num_updates(self)
    }
    fn should_stop(&self) -> bool {
        Agent::should_stop(self)
    }
    fn save(&self, path: &Path, extra: &serde_json::Value) -> Result<()> {
        Agent::save(self, path, extra)
    }
}

impl Algorithm for DrqV2 {
    fn config(&self) -> &Config {
        DrqV2::config(self)
    }
    fn obs_spec(&self) -> ObsSpec {
        DrqV2::obs_spec(self)
    }
    fn action_dim(&self) -> usize {
        DrqV2::action_dim(self)
    }
    fn set_step(&mut self, step: u64) {
        DrqV2::set_step(self, step)
    }
    fn act(&mut self, obs: &Tensor, eval: bool) -> Tensor {
        DrqV2::act(self, obs, eval)
    }
    fn update(&mut self, batch: &Batch) -> UpdateMetrics {
        DrqV2::update(self, batch)
    }
    fn num_updates(&self) -> u64 {
        DrqV2::num_updates(self)
    }
    fn should_stop(&self) -> bool {
        DrqV2::should_stop(self)
    }
    fn save(&self, path: &Path, extra: &serde_json::Value) -> Result<()> {
        DrqV2::save(self, path, extra)
    }
}

/// A fresh learner of `cfg.algo`.
pub fn new_algorithm(
    cfg: &Config,
    spec: ObsSpec,
    action_dim: usize,
    device: Device,
    seed: u64,
) -> Result<Box<dyn Algorithm>> {
    Ok(match cfg.algo {
        Algo::Cp3er => Box::new(Agent::new(cfg, spec, action_dim, device, seed)?),
        Algo::Drqv2 => Box::new(DrqV2::new(cfg, spec, action_dim, device, seed)?),
    })
}

/// The `format` tag in a checkpoint's safetensors header, read without loading its tensors.
pub fn checkpoint_format(path: &Path) -> Result<String> {
    use std::io::Read;
    let bad = |msg: String| Error::Checkpoint {
        path: path.to_path_buf(),
        msg,
    };
    let mut f = std::fs::File::open(path).map_err(|e| Error::Io {
        path: path.to_path_buf(),
        source: e,
    })?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len)
        .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
    let n = u64::from_le_bytes(len);
    if n > 100 << 20 {
        return Err(bad(format!("header of {n} bytes: not a checkpoint")));
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header)
        .map_err(|e| bad(format!("truncated header: {e}")))?;
    let v: serde_json::Value =
        serde_json::from_slice(&header).map_err(|e| bad(format!("header is not JSON: {e}")))?;
    v.get("__metadata__")
        .and_then(|m| m.get("format"))
        .and_then(|f| f.as_str())
        .map(str::to_string)
        .ok_or_else(|| bad("no format tag in the metadata".into()))
}

/// Loads a checkpoint of either algorithm (told by its format tag); returns it and its `extra`.
pub fn load_algorithm(
    path: &Path,
    device: Device,
) -> Result<(Box<dyn Algorithm>, serde_json::Value)> {
    if checkpoint_format(path)? == drqv2::FORMAT {
        let (a, extra) = DrqV2::load(path, device)?;
        Ok((Box::new(a), extra))
    } else {
        let (a, extra) = Agent::load(path, device)?;
        Ok((Box::new(a), extra))
    }
}
