//! `cp3er`: train and evaluate CP3ER agents on env servers over gRPC.
use anyhow::Result;
use clap::{Parser, Subcommand, ValueEnum};
use std::path::PathBuf;

mod config_cmd;
mod eval;
mod plot;
mod progress;
mod resolve;
mod run_config;
mod rundir;
mod status;
mod tensorboard;
mod train;
mod video;

#[derive(Parser, Debug)]
#[command(
    name = "cp3er",
    version,
    about = "CP3ER: consistency-policy visual RL, trained on env servers over gRPC"
)]
struct Cli {
    /// Log level (error, warn, info, debug, trace), or a tracing filter.
    #[arg(long, global = true, default_value = "info")]
    log: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Train an agent (Algorithm 1 of the paper).
    Train(Box<TrainArgs>),
    /// Print the effective config of a run as TOML: what `train` with the same options runs.
    Config(config_cmd::ConfigFlags),
    /// Evaluate a checkpoint: episodes' returns (and success rate), optionally a video.
    Eval(EvalArgs),
    /// Plot eval-return curves of one or more run directories into a PNG.
    Plot(PlotArgs),
    /// Print the version, the libtorch in use and the device training would use.
    Info(DeviceArg),
    /// Where each run directory at or below PATHS stands: frames of its budget, last
    /// evaluation, frames per second, time left, and training, finished or stopped (with the
    /// checkpoint `train --resume` goes on from).
    Status(StatusArgs),
}

/// Where tensors live.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// CUDA when libtorch sees a GPU, else CPU.
    Auto,
    Cpu,
    Cuda,
}

/// The algorithm `cp3er train` runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum AlgoChoice {
    /// CP3ER: consistency policy, MoG critic, PPE-regularized consistency loss.
    Cp3er,
    /// DrQ-v2: deterministic actor with scheduled noise, twin Q (the paper's baseline).
    Drqv2,
}

impl From<AlgoChoice> for cp3er_agent::Algo {
    fn from(a: AlgoChoice) -> Self {
        match a {
            AlgoChoice::Cp3er => cp3er_agent::Algo::Cp3er,
            AlgoChoice::Drqv2 => cp3er_agent::Algo::Drqv2,
        }
    }
}

/// Which observations the agent learns from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ObsChoice {
    /// Stacked RGB frames through the conv encoder (the paper).
    Pixels,
    /// The proprioceptive state vector (no rendering: fast on CPU).
    State,
}

/// Which RPC steps the sessions (`cp3er_fleet::StepRpc`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, ValueEnum)]
pub enum StepRpcChoice {
    /// One `StepStream` per session: no per-call setup, requests pipelined (unary `Step` for a
    /// server that refuses the stream).
    #[default]
    Stream,
    /// One unary `Step` call per agent step.
    Unary,
}

impl From<StepRpcChoice> for cp3er_fleet::StepRpc {
    fn from(s: StepRpcChoice) -> Self {
        match s {
            StepRpcChoice::Stream => cp3er_fleet::StepRpc::Stream,
            StepRpcChoice::Unary => cp3er_fleet::StepRpc::Unary,
        }
    }
}

/// How the env servers draw MuJoCo frames (env.proto `RenderQuality`).
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum RenderChoice {
    /// The model's own shadows and multisampling, as the suite renders them (the paper's frames).
    #[default]
    Suite,
    /// No shadows and no multisampling: frames 8-18x cheaper on a machine without a GPU, a mean
    /// difference of 1-11 of 255 per pixel from `suite`.
    Fast,
}

impl From<RenderChoice> for cp3er_proto::RenderQuality {
    fn from(r: RenderChoice) -> Self {
        match r {
            RenderChoice::Suite => cp3er_proto::RenderQuality::Suite,
            RenderChoice::Fast => cp3er_proto::RenderQuality::Fast,
        }
    }
}

#[derive(clap::Args, Debug)]
pub struct DeviceArg {
    /// Device: auto (CUDA if available), cpu or cuda.
    #[arg(long, value_enum, default_value = "auto")]
    pub device: DeviceChoice,
}

#[derive(clap::Args, Debug, Clone)]
pub struct ServerArgs {
    /// Env servers, comma-separated host:port; a name resolving to several hosts (a Kubernetes
    /// headless service) gives one server per host. Empty: start a local cp3er-env-server.
    #[arg(long, default_value = "")]
    pub servers: String,
    /// Shared token for servers that require one (sent as `authorization: Bearer`); also read
    /// from $CP3ER_ENV_TOKEN, the variable the env server, its probe and both clients read.
    #[arg(long, env = TOKEN_ENV, hide_env_values = true)]
    pub token: Option<String>,
    /// PEM file of the CA that signed the servers' TLS certificates; connects with TLS.
    #[arg(long)]
    pub tls_ca: Option<PathBuf>,
    /// Server name to check the certificates against (when addresses are resolved IPs).
    #[arg(long, requires = "tls_ca")]
    pub tls_domain: Option<String>,
    /// Deadline of one step or reset call, in seconds.
    #[arg(long, default_value_t = 60.0)]
    pub call_timeout: f64,
    /// How steps are sent: stream (one StepStream per session, requests written as soon as the
    /// actions are ready; unary Step for a server that refuses it) or unary (one Step call each).
    #[arg(long, value_enum, default_value = "stream")]
    pub step_rpc: StepRpcChoice,
}

#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// The options that decide the config (those `cp3er config` takes).
    #[command(flatten)]
    pub flags: config_cmd::ConfigFlags,
    /// Random seed of the agent and the env sessions.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[command(flatten)]
    pub servers: ServerArgs,
    /// Environments per server session; each agent step feeds servers x K transitions.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=256))]
    pub envs_per_server: u32,
    /// Run directory; default runs/<task>/<time>.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue the run in this directory from its latest checkpoint (same config and counters).
    #[arg(long, conflicts_with_all = ["task", "preset", "config", "out"])]
    pub resume: Option<PathBuf>,
    /// Save the replay buffer with every checkpoint (checkpoints/replay.bin: about one frame,
    /// 21 KB at 84x84, plus ~40 bytes per stored transition), so a resumed run keeps its data.
    #[arg(long)]
    pub save_replay: bool,
    /// Give up when no server has answered for this many seconds (a final checkpoint is written).
    #[arg(long, default_value_t = 300.0)]
    pub server_timeout: f64,
}

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// A checkpoint written by `cp3er train` (RUN_DIR/checkpoints/*.safetensors) or a run dir.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Number of episodes.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..=1000))]
    pub episodes: u64,
    /// Write the first episode as a video: .gif, or .mp4 (needs ffmpeg on PATH).
    #[arg(long)]
    pub video: Option<PathBuf>,
    /// Seed of the evaluation envs.
    #[arg(long, default_value_t = 100)]
    pub seed: u64,
    #[command(flatten)]
    pub servers: ServerArgs,
    #[command(flatten)]
    pub device: DeviceArg,
}

#[derive(clap::Args, Debug)]
pub struct PlotArgs {
    /// Run directories; runs of the same task and label are drawn as one mean curve with its
    /// min-max spread across seeds.
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// Output PNG.
    #[arg(long, default_value = "curves.png")]
    pub out: PathBuf,
    /// Plot the success rate instead of the return (Meta-World).
    #[arg(long)]
    pub success: bool,
}

#[derive(clap::Args, Debug)]
pub struct StatusArgs {
    /// Run directories, or folders searched for them (`cp3er train` writes to runs/ by
    /// default).
    #[arg(default_value = "runs")]
    pub paths: Vec<PathBuf>,
}

impl ServerArgs {
    /// Deadlines, token and TLS of every connection.
    pub fn client_options(&self) -> Result<cp3er_fleet::ClientOptions> {
        if !(self.call_timeout > 0.0 && self.call_timeout.is_finite()) {
            anyhow::bail!(
                "--call-timeout must be a positive number of seconds, got {}",
                self.call_timeout
            );
        }
        let tls_ca = match &self.tls_ca {
            Some(p) => Some(
                std::fs::read(p).map_err(|e| anyhow::anyhow!("--tls-ca {}: {e}", p.display()))?,
            ),
            None => None,
        };
        Ok(cp3er_fleet::ClientOptions {
            call_timeout: std::time::Duration::from_secs_f64(self.call_timeout),
            step_rpc: self.step_rpc.into(),
            token: self.token.clone(),
            tls_ca,
            tls_domain: self.tls_domain.clone(),
            ..cp3er_fleet::ClientOptions::default()
        })
    }
}

/// The token variable of every side: the env server, its probe, both clients and this CLI.
pub const TOKEN_ENV: &str = "CP3ER_ENV_TOKEN";

/// The tch device for a choice, with a clear error when CUDA is asked for but absent.
pub fn device(choice: DeviceChoice) -> Result<tch::Device> {
    Ok(match choice {
        DeviceChoice::Cpu => tch::Device::Cpu,
        DeviceChoice::Auto => tch::Device::cuda_if_available(),
        DeviceChoice::Cuda => {
            if !tch::Cuda::is_available() {
                anyhow::bail!(
                    "--device cuda: libtorch sees no CUDA device (use --device auto or cpu)"
                );
            }
            tch::Device::Cuda(0)
        }
    })
}

fn info(d: &DeviceArg) -> Result<()> {
    println!("cp3er {}", env!("CARGO_PKG_VERSION"));
    println!(
        "libtorch: cuda available = {}, cuda devices = {}, cudnn = {}",
        tch::Cuda::is_available(),
        tch::Cuda::device_count(),
        tch::Cuda::cudnn_is_available()
    );
    let dev = device(d.device)?;
    println!(
        "device: {}",
        match dev {
            tch::Device::Cuda(i) => format!("cuda:{i}"),
            _ => "cpu".to_string(),
        }
    );
    Ok(())
}

fn main() {
    // First, before any thread: SIGINT and SIGTERM go to one thread of their own, never to one
    // inside oneDNN's kernels (agent/core/src/signals.rs).
    if let Err(e) = cp3er_agent::signals::route_stop_signals() {
        eprintln!("error: routing SIGINT and SIGTERM to a thread of their own: {e}");
        std::process::exit(1);
    }
    let cli = Cli::parse();
    let filter = tracing_subscriber::EnvFilter::try_new(&cli.log)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    // Lines go above the progress bar while `cp3er train` shows one (see progress.rs).
    tracing_subscriber::util::SubscriberInitExt::init(progress::log_subscriber(
        filter,
        tty,
        progress::LogWriter,
    ));
    // Before any tensor: an update's freed tensors keep their pages (agent/core/src/heap.rs).
    let heap = cp3er_agent::heap::keep_freed_memory();
    tracing::debug!(?heap, "C heap thresholds");
    // The float32 products on oneDNN where it keeps float32's accuracy (agent/core/src/matmul.rs).
    if matches!(cli.command, Command::Train(_) | Command::Eval(_)) {
        let kernels = cp3er_agent::matmul::onednn_fp32_matmul();
        tracing::debug!(?kernels, "float32 matmul kernels");
    }
    let result = match &cli.command {
        Command::Train(a) => train::run(a),
        Command::Config(a) => config_cmd::run_cmd(a),
        Command::Eval(a) => eval::run_cmd(a),
        Command::Plot(a) => plot::run_cmd(a),
        Command::Info(a) => info(a),
        Command::Status(a) => status::run_cmd(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
