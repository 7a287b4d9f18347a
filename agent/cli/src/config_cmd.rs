//! `cp3er config`: prints the effective config of a run as TOML, exactly what `cp3er train` with
//! the same options would train with and record in its run directory's `config.toml`: both
//! commands take [`ConfigFlags`] and resolve it with [`ConfigFlags::resolve`].
use anyhow::Result;
use std::path::PathBuf;

use crate::{AlgoChoice, DeviceArg, ObsChoice, RenderChoice};

/// The options that decide a run's config: `cp3er config`'s, and flattened into `cp3er train`'s.
#[derive(clap::Args, Debug)]
pub struct ConfigFlags {
    /// Task, as the server names it: dmc/<domain>_<task>, metaworld/<name>-v3, gym/<id>.
    #[arg(long, default_value = "dmc/cheetah_run")]
    pub task: String,
    /// Algorithm: cp3er (the paper's method) or drqv2 (its baseline, on the same encoder,
    /// replay, loop and env fleet). Default: the config's (cp3er).
    #[arg(long, value_enum)]
    pub algo: Option<AlgoChoice>,
    /// Hyperparameter preset: dmc-medium, dmc-hard, metaworld, dmc-cpu, dmc-states (the
    /// paper's state-based table, at CPQL's widths; v2, action repeat 1; dmc-states@1 is v1, at
    /// action repeat 2) or tiny. Default:
    /// metaworld for metaworld/ tasks, dmc-hard for the DMC hard group (dog, humanoid), else
    /// dmc-medium; for pixels without a GPU, dmc-cpu v2 (the paper's method at CPU-sized
    /// networks and schedules, 64x64 images, fast frames: 0.6-1.0 hours per 100k frames on one
    /// core beside another run); dmc-cpu@1 is v1, the same at 32x32. The DMC presets add the
    /// task's release settings (walker: nstep 1, batch 512; DrQ-v2's noise schedule by task
    /// group); `cp3er config` prints the result.
    #[arg(long)]
    pub preset: Option<String>,
    /// A TOML config file, taken as given: fields not in it take the dmc-medium defaults, and
    /// no per-task settings are added.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override one config field, e.g. --set hidden_dim=256 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Training budget in environment frames (agent steps x action repeat); default: the preset's.
    #[arg(long)]
    pub frames: Option<u64>,
    /// Observations: pixels (the paper) or state (proprioceptive vector, fast on CPU).
    #[arg(long, value_enum, default_value = "pixels")]
    pub obs: ObsChoice,
    /// Rendered image side in pixels. Default: the config's `image_size` (84, the paper; 64
    /// in dmc-cpu v2, 32 in v1).
    #[arg(long, value_parser = clap::value_parser!(u32).range(16..=512))]
    pub image_size: Option<u32>,
    /// How the servers draw the frames (a resumed run keeps its own): suite (shadows and
    /// multisampling, the paper's frames) or fast (neither: 8-18x cheaper without a GPU).
    /// Default: the config's `render_quality` (suite; fast in dmc-cpu).
    #[arg(long, value_enum)]
    pub render_quality: Option<RenderChoice>,
    #[command(flatten)]
    pub device: DeviceArg,
}

impl ConfigFlags {
    /// The run's config ([`crate::resolve::resolve`]): --config or the preset (by default the
    /// task's paper preset, or the CPU preset for pixels on a machine where training would use
    /// the CPU), the task's release settings, then --set overrides, --algo, --frames,
    /// --image-size and --render-quality; with the line naming the task's settings.
    pub fn resolve(&self) -> Result<crate::resolve::Resolved> {
        let device = crate::device(self.device.device)?;
        let cpu_pixels = matches!(device, tch::Device::Cpu) && self.obs == ObsChoice::Pixels;
        Ok(crate::resolve::resolve(&crate::resolve::ConfigRequest {
            task: &self.task,
            preset: self.preset.as_deref(),
            config_file: self.config.as_deref(),
            set: &self.set,
            algo: self.algo.map(Into::into),
            frames: self.frames,
            image_size: self.image_size,
            render_quality: self.render_quality,
            cpu_pixels,
        })?)
    }
}

/// The effective config of `a`, with a comment header naming the task, the preset and its
/// version (where the config's name is a preset's), and the per-task settings.
pub fn render(a: &ConfigFlags) -> Result<String> {
    let r = a.resolve()?;
    let c = &r.config.agent;
    let mut preset = if cp3er_agent::Config::PRESETS.contains(&c.name.as_str()) {
        format!("# preset {} v{}\n", c.name, c.preset_version)
    } else {
        String::new()
    };
    if c.name == "dmc-states" {
        for (field, source) in cp3er_agent::config::dmc_states_sources(c.preset_version) {
            preset.push_str(&format!("#   {field}: {source}\n"));
        }
    }
    Ok(format!(
        "# cp3er config --task {}: the config `cp3er train` runs with these options\n{preset}# {}\n{}",
        a.task,
        r.task_settings,
        r.config.to_toml()
    ))
}

/// Runs `cp3er config`.
pub fn run_cmd(a: &ConfigFlags) -> Result<()> {
    print!("{}", render(a)?);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        a: ConfigFlags,
    }

    /// The printed config of `cp3er config ARGS`, parsed back.
    fn printed(args: &[&str]) -> Result<toml::Table> {
        let cli = Cli::try_parse_from(std::iter::once("config").chain(args.iter().copied()))?;
        Ok(toml::from_str(&render(&cli.a)?)?)
    }

    fn get<'a>(t: &'a toml::Table, k: &str) -> &'a toml::Value {
        t.get(k).unwrap_or_else(|| panic!("{k} missing"))
    }

    #[test]
    fn dmc_states_prints_each_value_with_its_source() {
        let args = [
            "config",
            "--task",
            "dmc/hopper_hop",
            "--preset",
            "dmc-states",
        ];
        let text = render(&Cli::try_parse_from(args).unwrap().a).unwrap();
        assert!(text.contains("# preset dmc-states v2"), "{text}");
        assert!(
            text.contains("#   batch_size = 256: CPQL main.py --batch_size"),
            "{text}"
        );
        let t: toml::Table = toml::from_str(&text).unwrap();
        for (k, v) in [
            ("hidden_dim", 256),
            ("batch_size", 256),
            ("nstep", 1),
            ("update_every_steps", 1),
            ("action_repeat", 1),
            ("seed_frames", 10_000),
            ("num_train_frames", 500_000),
        ] {
            assert_eq!(get(&t, k).as_integer(), Some(v), "{k}");
        }
        assert!(text.contains("#   action_repeat = 1: "), "{text}");
        // v1, the first state runs' preset, is v2 at action repeat 2.
        let v1 = printed(&["--task", "dmc/hopper_hop", "--preset", "dmc-states@1"]).unwrap();
        assert_eq!(get(&v1, "preset_version").as_integer(), Some(1));
        assert_eq!(get(&v1, "action_repeat").as_integer(), Some(2));
        assert_eq!(get(&v1, "update_every_steps").as_integer(), Some(1));
        // The pixel releases' per-task settings are not added to it (walker's batch 512).
        let w = printed(&["--task", "dmc/walker_run", "--preset", "dmc-states"]).unwrap();
        assert_eq!(get(&w, "batch_size").as_integer(), Some(256));
    }

    #[test]
    fn walker_walk_at_the_paper_preset_takes_the_release_walker_settings() {
        let t = printed(&["--task", "dmc/walker_walk", "--preset", "dmc-medium"]).unwrap();
        assert_eq!(get(&t, "nstep").as_integer(), Some(1));
        assert_eq!(get(&t, "batch_size").as_integer(), Some(512));
        assert_eq!(get(&t, "num_train_frames").as_integer(), Some(2_000_000));
        // dmc-cpu keeps its batch (a CPU deviation) and takes the walker's n-step.
        let t = printed(&["--task", "dmc/walker_walk", "--preset", "dmc-cpu"]).unwrap();
        assert_eq!(get(&t, "nstep").as_integer(), Some(1));
        assert_eq!(get(&t, "batch_size").as_integer(), Some(128));
    }

    #[test]
    fn drqv2_noise_schedules_follow_the_task_group() {
        for (task, want) in [
            ("dmc/finger_spin", "linear(1.0,0.1,100000)"),
            ("dmc/cheetah_run", "linear(1.0,0.1,500000)"),
            ("dmc/dog_run", "linear(1.0,0.1,2000000)"),
        ] {
            let t = printed(&["--task", task, "--algo", "drqv2", "--obs", "state"]).unwrap();
            assert_eq!(get(&t, "stddev_schedule").as_str(), Some(want), "{task}");
            assert_eq!(get(&t, "algo").as_str(), Some("drqv2"));
        }
        // Without a GPU, pixels default to dmc-cpu, which keeps the group's schedule too.
        let t = printed(&["--task", "dmc/finger_spin", "--device", "cpu"]).unwrap();
        assert_eq!(get(&t, "name").as_str(), Some("dmc-cpu"));
        assert_eq!(
            get(&t, "stddev_schedule").as_str(),
            Some("linear(1.0,0.1,100000)")
        );
    }

    #[test]
    fn set_wins_over_the_preset_and_the_task() {
        let t = printed(&[
            "--task",
            "dmc/walker_walk",
            "--preset",
            "dmc-medium",
            "--set",
            "nstep=3",
            "--set",
            "stddev_schedule=linear(1.0,0.1,7)",
            "--frames",
            "1000",
        ])
        .unwrap();
        assert_eq!(get(&t, "nstep").as_integer(), Some(3));
        assert_eq!(get(&t, "batch_size").as_integer(), Some(512));
        assert_eq!(
            get(&t, "stddev_schedule").as_str(),
            Some("linear(1.0,0.1,7)")
        );
        assert_eq!(get(&t, "num_train_frames").as_integer(), Some(1000));
    }

    #[test]
    fn an_unknown_task_gets_no_per_task_settings_and_says_so() {
        let cli = Cli::try_parse_from([
            "config",
            "--task",
            "dmc/walker_walkk",
            "--preset",
            "dmc-medium",
        ])
        .unwrap();
        let text = render(&cli.a).unwrap();
        assert!(
            text.contains("no per-task settings: dmc/walker_walkk is not a task"),
            "{text}"
        );
        let t: toml::Table = toml::from_str(&text).unwrap();
        let paper = cp3er_agent::Config::preset("dmc-medium").unwrap();
        assert_eq!(
            get(&t, "nstep").as_integer(),
            Some(paper.method.nstep as i64)
        );
        assert_eq!(
            get(&t, "stddev_schedule").as_str(),
            Some(paper.drqv2.stddev_schedule.as_str())
        );
    }

    #[test]
    fn image_size_and_render_quality_come_from_the_preset_and_the_flags_win() {
        let t = printed(&["--task", "dmc/walker_walk", "--preset", "dmc-cpu"]).unwrap();
        assert_eq!(get(&t, "image_size").as_integer(), Some(64));
        assert_eq!(get(&t, "render_quality").as_str(), Some("fast"));
        let t = printed(&["--task", "dmc/walker_walk", "--preset", "dmc-cpu@1"]).unwrap();
        assert_eq!(get(&t, "image_size").as_integer(), Some(32));
        assert_eq!(get(&t, "render_quality").as_str(), Some("fast"));
        let t = printed(&["--preset", "dmc-medium"]).unwrap();
        assert_eq!(get(&t, "image_size").as_integer(), Some(84));
        assert_eq!(get(&t, "render_quality").as_str(), Some("suite"));
        let t = printed(&[
            "--preset",
            "dmc-cpu",
            "--image-size",
            "48",
            "--render-quality",
            "suite",
        ])
        .unwrap();
        assert_eq!(get(&t, "image_size").as_integer(), Some(48));
        assert_eq!(get(&t, "render_quality").as_str(), Some("suite"));
    }

    #[test]
    fn dmc_cpu_is_v2_at_64x64_and_says_so() {
        let args = [
            "config",
            "--task",
            "dmc/cartpole_balance",
            "--preset",
            "dmc-cpu",
        ];
        let text = render(&Cli::try_parse_from(args).unwrap().a).unwrap();
        assert!(text.contains("\n# preset dmc-cpu v3\n"), "{text}");
        let t: toml::Table = toml::from_str(&text).unwrap();
        assert_eq!(get(&t, "name").as_str(), Some("dmc-cpu"));
        assert_eq!(get(&t, "preset_version").as_integer(), Some(3));
        assert_eq!(get(&t, "exploration_frames").as_integer(), Some(10_000));
        assert_eq!(get(&t, "image_size").as_integer(), Some(64));
        for (k, v) in [
            ("encoder_channels", 16),
            ("hidden_dim", 128),
            ("batch_size", 128),
        ] {
            assert_eq!(get(&t, k).as_integer(), Some(v), "{k}");
        }
        // Without a GPU and without --preset, pixels get v3 as well.
        let t = printed(&["--task", "dmc/cartpole_balance", "--device", "cpu"]).unwrap();
        assert_eq!(get(&t, "preset_version").as_integer(), Some(3));
        // v2 on request: the preset's 2000 exploration frames.
        let t = printed(&["--task", "dmc/cartpole_balance", "--preset", "dmc-cpu@2"]).unwrap();
        assert_eq!(get(&t, "preset_version").as_integer(), Some(2));
        assert_eq!(get(&t, "exploration_frames").as_integer(), Some(2000));
        assert_eq!(get(&t, "image_size").as_integer(), Some(64));
        // v1 on request.
        let t = printed(&["--task", "dmc/cartpole_balance", "--preset", "dmc-cpu@1"]).unwrap();
        assert_eq!(get(&t, "preset_version").as_integer(), Some(1));
        assert_eq!(get(&t, "image_size").as_integer(), Some(32));
    }

    #[test]
    fn bad_set_keys_and_values_name_the_field() {
        let e = printed(&["--set", "hiden_dim=3", "--obs", "state"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("hiden_dim") && e.contains("hidden_dim"), "{e}");
        let e = printed(&["--set", "batch_size=0", "--obs", "state"])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("--set") && e.contains("batch_size must be >= 1"),
            "{e}"
        );
        let e = printed(&["--set", "nstep", "--obs", "state"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("expected KEY=VALUE"), "{e}");
    }
}
