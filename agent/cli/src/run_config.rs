//! A run's whole config as config.toml records it: the agent's [`Config`] (method, DrQ-v2,
//! schedule) and the env servers' [`Render`] settings, which only this binary reads, where it
//! builds the sessions' options. One flat table of keys: `--set image_size=48` and
//! `--set hidden_dim=256` look the same.
use anyhow::{Context, Result};
use cp3er_agent::Config;
use serde::Serialize;
use std::path::Path;

use crate::RenderChoice;

/// How the env servers render observations (env.proto `SessionOptions.image_size` and
/// `render_quality`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct Render {
    /// Rendered image side in pixels (84, the paper; 64 in `dmc-cpu` from v2, 32 in v1).
    /// `--image-size` wins.
    pub image_size: u32,
    /// How the env servers draw frames: `suite` (the paper's) or `fast` (no shadows, no
    /// multisampling; `dmc-cpu`). `--render-quality` wins.
    pub render_quality: RenderChoice,
}

impl Render {
    /// The keys of config.toml that are render settings.
    pub const KEYS: [&'static str; 2] = ["image_size", "render_quality"];

    /// The render settings of preset `name` at `version` (see [`Config::preset`]): `dmc-cpu`
    /// from v2 draws 64x64 fast frames (v2's one change from v1, at 32x32; the reasons are in
    /// `dmc_cpu`'s doc comment in agent/core/src/config.rs); every other preset, and a name that
    /// is no preset's, the paper's 84x84 suite frames.
    pub fn preset(name: &str, version: u32) -> Render {
        match (name, version) {
            ("dmc-cpu", 1) => Render {
                image_size: 32,
                render_quality: RenderChoice::Fast,
            },
            ("dmc-cpu", _) => Render {
                image_size: 64,
                render_quality: RenderChoice::Fast,
            },
            _ => Render {
                image_size: 84,
                render_quality: RenderChoice::Suite,
            },
        }
    }

    /// The image side must be in [16, 512] pixels.
    pub fn validate(&self) -> cp3er_agent::Result<()> {
        if !(16..=512).contains(&self.image_size) {
            return Err(cp3er_agent::Error::Config(format!(
                "image_size must be in [16, 512] pixels, got {}",
                self.image_size
            )));
        }
        Ok(())
    }
}

/// The agent's config and the render settings, written as one flat TOML table.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RunConfig {
    #[serde(flatten)]
    pub agent: Config,
    #[serde(flatten)]
    pub render: Render,
}

impl RunConfig {
    /// Preset `name` (`NAME@VERSION` for an earlier version) with its render settings.
    pub fn preset(name: &str) -> cp3er_agent::Result<RunConfig> {
        let agent = Config::preset(name)?;
        let render = Render::preset(&agent.name, agent.preset_version);
        Ok(RunConfig { agent, render })
    }

    /// Every key of config.toml.
    pub fn keys() -> Vec<String> {
        let mut keys = Config::keys();
        keys.extend(Render::KEYS.iter().map(|k| k.to_string()));
        keys
    }

    /// Parses a config.toml. Missing agent fields take the `dmc-medium` defaults; a missing
    /// render field takes the value of the preset the file names at the version it names (a
    /// file from before the fields existed: 32 and fast for `dmc-cpu`, whose files from then
    /// have no `preset_version`, v1). An unknown key or a bad value is an error naming it.
    pub fn from_toml(text: &str) -> cp3er_agent::Result<RunConfig> {
        let table: toml::Table =
            toml::from_str(text).map_err(|e| cp3er_agent::Error::Config(e.to_string()))?;
        RunConfig::from_table(table)
    }

    /// [`RunConfig::from_toml`] of a parsed table.
    pub fn from_table(table: toml::Table) -> cp3er_agent::Result<RunConfig> {
        let agent = Config::from_table(table.clone(), &Render::KEYS)?;
        let preset = Render::preset(&agent.name, agent.preset_version);
        let bad = |k: &str, v: &toml::Value, allowed: &str| {
            cp3er_agent::Error::Config(format!("{k} must be {allowed}, got {v}"))
        };
        let image_size = match table.get("image_size") {
            None => preset.image_size,
            Some(v) => v
                .as_integer()
                .and_then(|i| u32::try_from(i).ok())
                .ok_or_else(|| bad("image_size", v, "in [16, 512] pixels"))?,
        };
        let render_quality = match table.get("render_quality") {
            None => preset.render_quality,
            Some(v) => match v.as_str() {
                Some("suite") => RenderChoice::Suite,
                Some("fast") => RenderChoice::Fast,
                _ => return Err(bad("render_quality", v, "\"suite\" or \"fast\"")),
            },
        };
        let render = Render {
            image_size,
            render_quality,
        };
        render.validate()?;
        Ok(RunConfig { agent, render })
    }

    /// Reads a config.toml ([`RunConfig::from_toml`]).
    pub fn from_file(path: &Path) -> Result<RunConfig> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        RunConfig::from_toml(&text).with_context(|| format!("{}", path.display()))
    }

    /// The flat table of config.toml.
    pub fn to_table(&self) -> toml::Table {
        // Plain fields and unit enums always serialize.
        toml::Table::try_from(self).unwrap_or_default()
    }

    /// The config as config.toml's text, in the fields' order (the agent's sections, then the
    /// render settings).
    pub fn to_toml(&self) -> String {
        // Plain fields and unit enums always serialize.
        toml::to_string(self).unwrap_or_default()
    }

    /// Both parts' ranges.
    pub fn validate(&self) -> cp3er_agent::Result<()> {
        self.agent.validate()?;
        self.render.validate()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_size_and_render_quality_come_from_the_preset_old_files_keep_theirs() {
        let cpu = RunConfig::preset("dmc-cpu").unwrap();
        assert_eq!(
            (cpu.render, cpu.agent.preset_version),
            (Render::preset("dmc-cpu", 3), 3)
        );
        assert_eq!(Render::preset("dmc-cpu", 2), cpu.render);
        assert_eq!(
            (cpu.render.image_size, cpu.render.render_quality),
            (64, RenderChoice::Fast)
        );
        let v1 = RunConfig::preset("dmc-cpu@1").unwrap();
        assert_eq!(v1.render.image_size, 32);
        // v2 is v1 with 64x64 images: every agent field but the version the same.
        let v2 = RunConfig::preset("dmc-cpu@2").unwrap();
        let mut v1_agent = v1.agent.clone();
        v1_agent.preset_version = 2;
        assert_eq!(v1_agent, v2.agent);
        assert_eq!(v2.render, cpu.render);
        let paper = RunConfig::preset("dmc-medium").unwrap();
        assert_eq!(
            (paper.render.image_size, paper.render.render_quality),
            (84, RenderChoice::Suite)
        );
        // A config.toml without the fields (written before they existed, and before v2): the
        // values of the preset it names, at v1.
        let old = RunConfig::from_toml("name = \"dmc-cpu\"\nhidden_dim = 128").unwrap();
        assert_eq!(
            (old.render, old.agent.preset_version),
            (Render::preset("dmc-cpu", 1), 1)
        );
        assert_eq!(old.render.image_size, 32);
        let old = RunConfig::from_toml("name = \"dmc-cpu\"\nimage_size = 48").unwrap();
        assert_eq!(
            (old.render.image_size, old.render.render_quality),
            (48, RenderChoice::Fast)
        );
        let other = RunConfig::from_toml("name = \"mine\"").unwrap();
        assert_eq!(other.render, Render::preset("mine", 1));
        // Written and read back unchanged, with flat keys.
        for c in [&cpu, &v1, &paper] {
            assert_eq!(&RunConfig::from_toml(&c.to_toml()).unwrap(), c);
        }
        let text = cpu.to_toml();
        assert!(
            text.starts_with("name = \"dmc-cpu\"\npreset_version = 3\n"),
            "{text}"
        );
        assert!(
            text.trim_end().ends_with("render_quality = \"fast\""),
            "{text}"
        );
        for line in [
            "preset_version = 3\n",
            "exploration_frames = 10000\n",
            "image_size = 64\n",
            "render_quality = \"fast\"\n",
            "hidden_dim = 128\n",
        ] {
            assert!(text.contains(line), "{line:?} not in {text}");
        }
        let no_size = |c: &RunConfig| {
            c.to_toml()
                .lines()
                .filter(|l| !l.starts_with("image_size"))
                .collect::<Vec<_>>()
                .join("\n")
        };
        assert_eq!(
            RunConfig::from_toml(&no_size(&cpu))
                .unwrap()
                .render
                .image_size,
            64
        );
        assert_eq!(
            RunConfig::from_toml(&no_size(&v1))
                .unwrap()
                .render
                .image_size,
            32
        );
    }

    #[test]
    fn bad_render_values_and_unknown_keys_are_refused_by_name() {
        for (text, needle) in [
            (
                "image_size = 8",
                "image_size must be in [16, 512] pixels, got 8",
            ),
            (
                "image_size = -3",
                "image_size must be in [16, 512] pixels, got -3",
            ),
            (
                "render_quality = \"nice\"",
                "render_quality must be \"suite\" or \"fast\"",
            ),
            ("hidden_dimm = 3", "unknown field `hidden_dimm`"),
            ("hidden_dim = 0", "hidden_dim must be >= 1, got 0"),
        ] {
            let e = RunConfig::from_toml(text).unwrap_err().to_string();
            assert!(e.contains(needle), "{text}: {e}");
        }
        // The unknown key's error lists every known key, the render keys among them; the
        // agent's own config knows none of those.
        let e = RunConfig::from_toml("x = 1").unwrap_err().to_string();
        assert!(e.contains("hidden_dim") && e.contains("image_size"), "{e}");
        let e = Config::from_toml("image_size = 64")
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown field `image_size`"), "{e}");
    }
}
