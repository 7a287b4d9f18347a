//! The effective config of a run: what `cp3er train` runs, `cp3er config` prints and the run
//! directory's `config.toml` records. One order of precedence, lowest first:
//!
//! 1. the preset: `--preset`, else the task's ([`task_settings::default_preset`]), or
//!    `dmc-cpu` for pixels without a GPU (not for Meta-World tasks);
//! 2. the task's release settings ([`task_settings::apply`]);
//! 3. `--set KEY=VALUE` overrides, in order;
//! 4. `--algo`, `--frames`, `--image-size` and `--render-quality`.
//!
//! A `--config FILE` replaces steps 1 and 2: the file is taken as given (fields it lacks take the
//! `dmc-medium` defaults, no per-task settings are added); steps 3 and 4 still apply.
use std::path::Path;

use crate::run_config::RunConfig;
use crate::RenderChoice;
use cp3er_agent::task_settings::{self, Applied};
use cp3er_agent::{Algo, Error, Result};

/// The preset a CPU-only pixel run gets when neither `--preset` nor `--config` is given.
pub const CPU_PRESET: &str = "dmc-cpu";

/// What the command line asks for.
#[derive(Clone, Debug, Default)]
pub struct ConfigRequest<'a> {
    /// The task, e.g. `dmc/walker_walk`.
    pub task: &'a str,
    /// `--preset`.
    pub preset: Option<&'a str>,
    /// `--config`.
    pub config_file: Option<&'a Path>,
    /// `--set KEY=VALUE`, in order.
    pub set: &'a [String],
    /// `--algo`.
    pub algo: Option<Algo>,
    /// `--frames`.
    pub frames: Option<u64>,
    /// `--image-size`.
    pub image_size: Option<u32>,
    /// `--render-quality`.
    pub render_quality: Option<RenderChoice>,
    /// Pixels on a machine without a GPU (picks [`CPU_PRESET`] when no preset is named).
    pub cpu_pixels: bool,
}

/// The effective config and what the per-task step did.
#[derive(Clone, Debug)]
pub struct Resolved {
    /// The config the run trains with, and its render settings.
    pub config: RunConfig,
    /// The per-task settings applied, or why none were.
    pub task_settings: Applied,
}

/// The effective config of `req` (see the module doc for the order).
pub fn resolve(req: &ConfigRequest) -> Result<Resolved> {
    let (mut config, task_settings) = match req.config_file {
        Some(f) => {
            let text = std::fs::read_to_string(f)
                .map_err(|e| Error::Request(format!("--config {}: {e}", f.display())))?;
            let c = RunConfig::from_toml(&text)
                .map_err(|e| Error::Request(format!("--config {}: {e}", f.display())))?;
            (c, Applied::ConfigFile)
        }
        None => {
            let name = req.preset.unwrap_or_else(|| default_preset(req));
            let mut c =
                RunConfig::preset(name).map_err(|e| Error::Request(format!("--preset: {e}")))?;
            let applied = task_settings::apply(&mut c.agent, req.task);
            (c, applied)
        }
    };
    if !req.set.is_empty() {
        config = apply_sets(&config, req.set)?;
    }
    if let Some(algo) = req.algo {
        config.agent.algo = algo;
    }
    if let Some(f) = req.frames {
        config.agent.schedule.num_train_frames = f;
    }
    if let Some(s) = req.image_size {
        config.render.image_size = s;
    }
    if let Some(q) = req.render_quality {
        config.render.render_quality = q;
    }
    config.validate()?;
    Ok(Resolved {
        config,
        task_settings,
    })
}

/// The preset of a request that names none.
fn default_preset(req: &ConfigRequest) -> &'static str {
    if req.cpu_pixels && !req.task.starts_with("metaworld/") {
        CPU_PRESET
    } else {
        task_settings::default_preset(req.task)
    }
}

/// `cfg` with `KEY=VALUE` overrides applied in order; an unknown key is an error naming it and
/// listing the fields, a bad value one naming the field and its range.
pub fn apply_sets(cfg: &RunConfig, sets: &[String]) -> Result<RunConfig> {
    let mut table = cfg.to_table();
    for kv in sets {
        let Some((k, v)) = kv.split_once('=') else {
            return Err(Error::Request(format!(
                "--set {kv:?}: expected KEY=VALUE, e.g. --set hidden_dim=256"
            )));
        };
        let (k, v) = (k.trim(), v.trim());
        if !table.contains_key(k) {
            let keys: Vec<&String> = table.keys().collect();
            return Err(Error::Request(format!(
                "--set: unknown config field {k:?}; fields are: {keys:?}"
            )));
        }
        // A TOML value (number, bool, quoted string), else the text as a string.
        let value: toml::Value = toml::from_str::<toml::Table>(&format!("x = {v}"))
            .ok()
            .and_then(|mut t| t.remove("x"))
            .unwrap_or_else(|| toml::Value::String(v.to_string()));
        table.insert(k.to_string(), value);
    }
    RunConfig::from_table(table).map_err(|e| Error::Request(format!("--set: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req(task: &str) -> ConfigRequest<'_> {
        ConfigRequest {
            task,
            ..ConfigRequest::default()
        }
    }

    #[test]
    fn the_group_picks_the_preset_and_the_cpu_picks_dmc_cpu() {
        let name = |r: ConfigRequest| resolve(&r).unwrap().config.agent.name;
        assert_eq!(name(req("dmc/dog_run")), "dmc-hard");
        assert_eq!(name(req("dmc/cheetah_run")), "dmc-medium");
        assert_eq!(name(req("metaworld/reach-v3")), "metaworld");
        let cpu = |task| ConfigRequest {
            cpu_pixels: true,
            ..req(task)
        };
        assert_eq!(name(cpu("dmc/dog_run")), "dmc-cpu");
        assert_eq!(name(cpu("metaworld/reach-v3")), "metaworld");
    }

    #[test]
    fn precedence_is_preset_then_task_then_set_then_flags() {
        let set = ["batch_size=64".to_string(), "algo=\"drqv2\"".to_string()];
        let r = resolve(&ConfigRequest {
            set: &set,
            algo: Some(Algo::Cp3er),
            frames: Some(5000),
            ..req("dmc/walker_walk")
        })
        .unwrap();
        let c = r.config.agent;
        assert_eq!((c.method.nstep, c.method.batch_size), (1, 64));
        assert_eq!((c.algo, c.schedule.num_train_frames), (Algo::Cp3er, 5000));
        assert!(matches!(r.task_settings, Applied::Task { .. }));
        assert!(
            r.task_settings.to_string().contains("nstep = 1"),
            "{}",
            r.task_settings
        );
    }

    #[test]
    fn set_reaches_every_section_and_the_render_settings_by_their_flat_keys() {
        let set = [
            "image_size=48",
            "stddev_clip=0.5",
            "seed_frames=7",
            "hidden_dim=64",
        ]
        .map(String::from);
        let c = resolve(&ConfigRequest {
            set: &set,
            preset: Some("dmc-cpu"),
            ..req("dmc/cartpole_balance")
        })
        .unwrap()
        .config;
        assert_eq!(
            (
                c.render.image_size,
                c.agent.drqv2.stddev_clip,
                c.agent.schedule.seed_frames,
                c.agent.method.hidden_dim
            ),
            (48, 0.5, 7, 64)
        );
        assert_eq!(c.render.render_quality, RenderChoice::Fast);
        let refused = |kv: &str| {
            resolve(&ConfigRequest {
                set: &[kv.to_string()],
                ..req("dmc/cartpole_balance")
            })
            .unwrap_err()
            .to_string()
        };
        let e = refused("image_sise=48");
        assert!(
            e.contains("unknown config field \"image_sise\"") && e.contains("\"image_size\""),
            "{e}"
        );
        let e = refused("image_size=8");
        assert!(
            e.contains("image_size must be in [16, 512] pixels, got 8"),
            "{e}"
        );
        let e = refused("render_quality=nice");
        assert!(e.contains("render_quality must be"), "{e}");
    }

    #[test]
    fn a_config_file_is_taken_as_given() {
        let dir = std::env::temp_dir().join(format!("cp3er-resolve-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("c.toml");
        std::fs::write(&f, "name = \"dmc-medium\"\nnstep = 3\n").unwrap();
        let r = resolve(&ConfigRequest {
            config_file: Some(&f),
            ..req("dmc/walker_walk")
        })
        .unwrap();
        assert_eq!(
            (
                r.config.agent.method.nstep,
                r.config.agent.method.batch_size
            ),
            (3, 256)
        );
        assert_eq!(r.task_settings, Applied::ConfigFile);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_bad_preset_names_the_option_and_the_known_ones() {
        let e = resolve(&ConfigRequest {
            preset: Some("nope"),
            ..req("dmc/walker_walk")
        })
        .unwrap_err()
        .to_string();
        assert!(e.starts_with("--preset") && e.contains("nope") && e.contains("dmc-medium"));
    }
}
