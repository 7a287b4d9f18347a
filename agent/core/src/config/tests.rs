//! Presets and old files, and every range `Config::validate` refuses, by field name.
use super::*;

/// The error for `cfg`, which must name `field` and `range`.
fn refused(cfg: Config, field: &str, range: &str) {
    let e = cfg
        .validate()
        .expect_err(&format!("{field}: a bad value was accepted"))
        .to_string();
    assert!(e.contains(field) && e.contains(range), "{field}: {e}");
}

#[test]
fn presets_and_defaults_are_valid() {
    for name in Config::PRESETS {
        Config::preset(name).unwrap().validate().unwrap();
    }
}

#[test]
fn image_size_and_render_quality_are_preset_fields_old_files_keep_theirs() {
    let cpu = Config::preset("dmc-cpu").unwrap();
    assert_eq!(
        (cpu.image_size, cpu.render_quality, cpu.preset_version),
        (64, RenderQuality::Fast, 2)
    );
    let paper = Config::preset("dmc-medium").unwrap();
    assert_eq!(
        (paper.image_size, paper.render_quality, paper.preset_version),
        (84, RenderQuality::Suite, 1)
    );
    // A config.toml without the fields (written before they existed, and before v2): the
    // values of the preset it names, at v1.
    let old = Config::from_toml("name = \"dmc-cpu\"\nhidden_dim = 128").unwrap();
    assert_eq!(
        (old.image_size, old.render_quality, old.preset_version),
        (32, RenderQuality::Fast, 1)
    );
    let old = Config::from_toml("name = \"dmc-cpu\"\nimage_size = 48").unwrap();
    assert_eq!(
        (old.image_size, old.render_quality),
        (48, RenderQuality::Fast)
    );
    let other = Config::from_toml("name = \"mine\"").unwrap();
    assert_eq!(
        (other.image_size, other.render_quality),
        (84, RenderQuality::Suite)
    );
    // Written and read back unchanged.
    assert_eq!(Config::from_toml(&cpu.to_toml()).unwrap(), cpu);
    assert!(cpu.to_toml().contains("preset_version = 2\n"));
    refused(
        Config {
            image_size: 8,
            ..Config::default()
        },
        "image_size",
        "in [16, 512]",
    );
}

#[test]
fn dmc_cpu_v2_is_v1_at_64x64_and_v1_stays_reachable() {
    let v2 = Config::preset("dmc-cpu").unwrap();
    let v1 = Config::preset("dmc-cpu@1").unwrap();
    assert_eq!(Config::preset("dmc-cpu@2").unwrap(), v2);
    assert_eq!((v1.name.as_str(), v1.preset_version), ("dmc-cpu", 1));
    assert_eq!(
        (
            v1.image_size,
            v1.encoder_channels,
            v1.hidden_dim,
            v1.batch_size
        ),
        (32, 16, 128, 128)
    );
    // v2 is v1 with 64x64 images: every other field the same.
    assert_eq!(
        Config {
            preset_version: 2,
            image_size: 64,
            ..v1.clone()
        },
        v2
    );
    // A file of a v1 run reads back as v1, one of a v2 run as v2.
    assert_eq!(Config::from_toml(&v1.to_toml()).unwrap(), v1);
    let no_size = |c: &Config| {
        c.to_toml()
            .lines()
            .filter(|l| !l.starts_with("image_size"))
            .collect::<Vec<_>>()
            .join("\n")
    };
    assert_eq!(Config::from_toml(&no_size(&v2)).unwrap().image_size, 64);
    assert_eq!(Config::from_toml(&no_size(&v1)).unwrap().image_size, 32);
    // Other presets have one version; unknown versions and names are refused by name.
    assert_eq!(
        Config::preset("dmc-medium@1").unwrap(),
        Config::preset("dmc-medium").unwrap()
    );
    for bad in [
        "dmc-cpu@3",
        "dmc-cpu@0",
        "dmc-cpu@x",
        "dmc-medium@2",
        "nope@1",
    ] {
        let e = Config::preset(bad).unwrap_err().to_string();
        assert!(e.contains(bad), "{bad}: {e}");
    }
    refused(
        Config {
            preset_version: 0,
            ..Config::default()
        },
        "preset_version",
        ">= 1",
    );
}

#[test]
fn loop_counters_that_would_hang_or_divide_by_zero_are_refused() {
    let d = Config::default;
    refused(
        Config {
            update_every_steps: 0,
            ..d()
        },
        "update_every_steps",
        ">= 1",
    );
    refused(
        Config {
            action_repeat: 0,
            ..d()
        },
        "action_repeat",
        "[1, 4294967295]",
    );
    refused(
        Config {
            action_repeat: 1 << 32,
            ..d()
        },
        "action_repeat",
        "[1, 4294967295]",
    );
    refused(
        Config {
            eval_every_frames: 0,
            ..d()
        },
        "eval_every_frames",
        ">= 1",
    );
    refused(
        Config {
            checkpoint_every_frames: 0,
            ..d()
        },
        "checkpoint_every_frames",
        ">= 1",
    );
    refused(
        Config {
            frame_stack: 0,
            ..d()
        },
        "frame_stack",
        "[1, 4294967295]",
    );
    // The same through a config file.
    let e = Config::from_toml("update_every_steps = 0")
        .unwrap_err()
        .to_string();
    assert!(e.contains("update_every_steps must be >= 1, got 0"), "{e}");
}

#[test]
fn sizes_and_counts_below_their_minimum_are_refused() {
    let d = Config::default;
    refused(
        Config {
            batch_size: 0,
            ..d()
        },
        "batch_size",
        ">= 1",
    );
    refused(
        Config {
            feature_dim: 0,
            ..d()
        },
        "feature_dim",
        ">= 1",
    );
    refused(
        Config {
            hidden_dim: 0,
            ..d()
        },
        "hidden_dim",
        ">= 1",
    );
    refused(
        Config {
            encoder_channels: 0,
            ..d()
        },
        "encoder_channels",
        ">= 1",
    );
    refused(
        Config {
            num_mixtures: 0,
            ..d()
        },
        "num_mixtures",
        ">= 1",
    );
    refused(
        Config {
            num_target_samples: 0,
            ..d()
        },
        "num_target_samples",
        ">= 1",
    );
    refused(
        Config {
            num_noise_levels: 1,
            ..d()
        },
        "num_noise_levels",
        ">= 2",
    );
    refused(
        Config {
            replay_capacity: 0,
            ..d()
        },
        "replay_capacity",
        ">= 1",
    );
    refused(Config { nstep: 0, ..d() }, "nstep", ">= 1");
    refused(
        Config {
            time_embed_dim: 7,
            ..d()
        },
        "time_embed_dim",
        "even and >= 4",
    );
    refused(
        Config {
            time_embed_dim: 2,
            ..d()
        },
        "time_embed_dim",
        "even and >= 4",
    );
    refused(
        Config {
            shift_pad: -1,
            ..d()
        },
        "shift_pad",
        ">= 0",
    );
}

#[test]
fn rates_and_scales_outside_their_interval_are_refused() {
    let d = Config::default;
    for lr in [0.0, -1e-4, f64::NAN, f64::INFINITY] {
        refused(Config { lr, ..d() }, "lr", "a finite number > 0");
    }
    refused(
        Config {
            adam_eps: 0.0,
            ..d()
        },
        "adam_eps",
        "> 0",
    );
    refused(
        Config {
            adam_beta1: 1.0,
            ..d()
        },
        "adam_beta1",
        "in [0, 1)",
    );
    refused(
        Config {
            adam_beta2: -0.1,
            ..d()
        },
        "adam_beta2",
        "in [0, 1)",
    );
    refused(Config { tau: 1.5, ..d() }, "tau", "in [0, 1]");
    refused(
        Config {
            gamma: f64::NAN,
            ..d()
        },
        "gamma",
        "in [0, 1]",
    );
    refused(
        Config {
            critic_init_scale: 0.0,
            ..d()
        },
        "critic_init_scale",
        "> 0",
    );
    refused(
        Config {
            sigma_min: 0.0,
            ..d()
        },
        "sigma_min",
        "> 0",
    );
    refused(
        Config {
            sigma_max: 0.001,
            ..d()
        },
        "sigma_max",
        "> sigma_min = 0.002",
    );
    refused(Config { rho: -7.0, ..d() }, "rho", "> 0");
    refused(
        Config {
            sigma_data: 0.0,
            ..d()
        },
        "sigma_data",
        "> 0",
    );
    refused(Config { eta: -0.05, ..d() }, "eta", ">= 0");
    refused(
        Config {
            ppe_alpha: -2.0,
            ..d()
        },
        "ppe_alpha",
        ">= 0",
    );
    refused(
        Config {
            dormant_tau: -0.1,
            ..d()
        },
        "dormant_tau",
        ">= 0",
    );
    // The edges of the ranges are allowed.
    Config {
        tau: 1.0,
        gamma: 0.0,
        ppe_alpha: 0.0,
        eta: 0.0,
        adam_beta1: 0.0,
        ..d()
    }
    .validate()
    .unwrap();
}
