//! CP3ER (NeurIPS 2024): a consistency policy for visual RL, regularized by prioritized
//! proximal experience. One module per concept of the paper.
//!
//! - [`config`]: every hyperparameter in sections (method, DrQ-v2, schedule), presets,
//!   ablation switches. [`task_settings`]: the releases' per-task settings of the DMC tasks.
//! - [`encoder`]: the DrQ-v2 conv encoder. [`augment`]: random shift.
//! - [`consistency`]: Karras noise levels, boundary scalings, denoiser, sampling, eq. 7.
//! - [`critic`]: the mixture-of-Gaussians critic, eq. 9.
//! - [`replay`]: multi-stream n-step replay with PPE sampling, eq. 8.
//! - [`agent`]: the update (Algorithms 2 and 3). [`dormant`]: section 3.3.
//! - [`drqv2`]: the DrQ-v2 baseline on the same parts; [`algo`]: the interface both implement.
//! - [`checkpoint`]: exact, atomic, checksummed checkpoints. [`adam`]: Adam with saveable state.
//! - [`noise`]: the seeded ChaCha stream all of the agent's randomness comes from.
//! - [`heap`]: the C heap's settings a CPU training binary sets (freed tensor memory kept).
//!   [`matmul`]: the float32 products' kernels it sets (oneDNN where it keeps float32's accuracy).
//!
//! A training loop, in the order of Algorithm 1:
//! ```no_run
//! use cp3er_agent::{Agent, Config, ObsRef, ObsSpec, Replay};
//! # fn main() -> cp3er_agent::Result<()> {
//! let cfg = Config::preset("dmc-medium")?;
//! let spec = ObsSpec::pixels(9, 84, 84);
//! let mut agent = Agent::new(&cfg, spec, 6, tch::Device::cuda_if_available(), 1)?;
//! let mut replay = Replay::new(cfg.method.replay_capacity, spec, cfg.schedule.frame_stack, 6, cfg.method.nstep, cfg.method.gamma, cfg.method.sampler())?;
//! let mut rng = cp3er_agent::noise::rng_from_seed(2);
//! let first = vec![0u8; 9 * 84 * 84];
//! replay.start_episode(0, ObsRef { pixels: Some(&first), state: None })?;
//! // ... a = agent.act(&obs, false); step the env; replay.push(0, Transition { .. })?;
//! let batch = replay.sample(cfg.method.batch_size, &mut rng)?;
//! let metrics = agent.update(&batch);
//! agent.save("ckpt.safetensors", &serde_json::json!({"frames": 0}))?;
//! # let _ = metrics; Ok(()) }
//! ```
pub mod adam;
pub mod agent;
pub mod algo;
pub mod augment;
#[cfg(feature = "introspection")]
pub mod bench_doc;
pub mod checkpoint;
pub mod config;
pub mod consistency;
pub mod critic;
pub mod dormant;
pub mod drqv2;
pub mod encoder;
pub mod heap;
pub mod matmul;
pub mod noise;
pub mod replay;
mod setup;
pub mod signals;
pub mod task_settings;

pub use agent::{Agent, UpdateMetrics};
pub use algo::{load_algorithm, new_algorithm, Algorithm};
pub use config::{
    ActorInput, Algo, Config, ConsistencyTarget, CriticKind, DenoiserClamp, Drqv2Settings, Method,
    Precision, Proxy, Schedule,
};
pub use drqv2::DrqV2;
pub use replay::{Batch, ObsRef, Replay, Sampler, Transition};
pub use task_settings::TaskGroup;

use std::path::{Path, PathBuf};

/// What the agent observes. Pixel mode uses the conv encoder; state mode feeds the vector
/// straight to the same actor and critic. If both are given, the agent uses the pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ObsSpec {
    /// Stacked pixels (channels, height, width), e.g. (9, 84, 84) for 3 RGB frames.
    pub pixels: Option<(usize, usize, usize)>,
    /// Length of a proprioceptive state vector.
    pub state_dim: Option<usize>,
}

impl ObsSpec {
    /// Pixel observations of shape (channels, height, width).
    pub fn pixels(c: usize, h: usize, w: usize) -> ObsSpec {
        ObsSpec {
            pixels: Some((c, h, w)),
            state_dim: None,
        }
    }
    /// State-vector observations of length `d`.
    pub fn state(d: usize) -> ObsSpec {
        ObsSpec {
            pixels: None,
            state_dim: Some(d),
        }
    }
}

/// Errors of the agent library.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(
        "unknown preset {0:?} (known: dmc-medium, dmc-hard, metaworld, dmc-cpu (v3; dmc-cpu@1 and @2 for v1 and v2), dmc-states (v2; dmc-states@1 for v1), tiny)"
    )]
    UnknownPreset(String),
    #[error("invalid config: {0}")]
    Config(String),
    /// A bad command-line request; the message names the option (`--set`, `--preset`, ...).
    #[error("{0}")]
    Request(String),
    #[error("invalid observation spec: {0}")]
    ObsSpec(String),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("checkpoint {path}: {msg}")]
    Checkpoint { path: PathBuf, msg: String },
    #[error("replay: {0}")]
    Replay(String),
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
}

impl Error {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Error {
        Error::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// Held while a network is seeded and initialized: weight init draws from torch's process-wide
/// generator, so agents built on several threads at once would otherwise get each other's draws.
/// Code that builds networks outside [`Agent::new`] and [`DrqV2::new`] (which take it in their
/// shared setup) takes it too.
pub fn init_lock() -> std::sync::MutexGuard<'static, ()> {
    static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
    INIT.lock().unwrap_or_else(|e| e.into_inner())
}

/// Result with the library's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
