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

/// `Config::default()` with each `(key, TOML value)` set in its flat table, not validated: a
/// key reaches its field whatever section holds it.
fn with(pairs: &[(&str, &str)]) -> Config {
    let mut t = Config::default().to_table();
    for (k, v) in pairs {
        assert!(t.contains_key(*k), "{k} is no config key");
        let one: toml::Table = toml::from_str(&format!("x = {v}")).unwrap();
        t.insert(k.to_string(), one["x"].clone());
    }
    t.try_into().unwrap()
}

#[test]
fn presets_and_defaults_are_valid() {
    for name in Config::PRESETS {
        Config::preset(name).unwrap().validate().unwrap();
    }
}

#[test]
fn files_read_back_unchanged_with_flat_keys_and_unknown_keys_refused() {
    let cpu = Config::preset("dmc-cpu").unwrap();
    assert_eq!(Config::from_toml(&cpu.to_toml()).unwrap(), cpu);
    let text = cpu.to_toml();
    // Each section's fields are top-level keys, as in the flat files written before sections.
    for line in [
        "preset_version = 3\n",
        "hidden_dim = 128\n",
        "stddev_clip = 0.3\n",
        "seed_frames = 1000\n",
    ] {
        assert!(text.contains(line), "{line:?} not in {text}");
    }
    assert!(!text.contains('['), "no TOML tables: {text}");
    // A flat file of the form every run directory holds, sections filled from its keys and
    // the defaults.
    let old =
        Config::from_toml("name = \"dmc-cpu\"\nhidden_dim = 128\nnum_train_frames = 5\n").unwrap();
    assert_eq!(
        (
            old.method.hidden_dim,
            old.schedule.num_train_frames,
            old.preset_version
        ),
        (128, 5, 1)
    );
    assert_eq!(old.method.batch_size, Config::default().method.batch_size);
    // An unknown key is refused by name, with the known ones; `others` lets the binary's own
    // keys through.
    let e = Config::from_toml("hidden_dimm = 3")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("unknown field `hidden_dimm`") && e.contains("hidden_dim,"),
        "{e}"
    );
    let t: toml::Table = toml::from_str("image_size = 64\nhidden_dim = 64").unwrap();
    assert!(Config::from_table(t.clone(), &[]).is_err());
    assert_eq!(
        Config::from_table(t, &["image_size"])
            .unwrap()
            .method
            .hidden_dim,
        64
    );
    // Every key appears once, whatever section holds it.
    let keys = Config::keys();
    let mut unique = keys.clone();
    unique.sort();
    unique.dedup();
    assert_eq!(unique.len(), keys.len());
}

#[test]
fn dmc_cpu_versions_differ_where_their_doc_says_and_earlier_ones_stay_reachable() {
    let v3 = Config::preset("dmc-cpu").unwrap();
    let v2 = Config::preset("dmc-cpu@2").unwrap();
    let v1 = Config::preset("dmc-cpu@1").unwrap();
    assert_eq!(Config::preset("dmc-cpu@3").unwrap(), v3);
    assert_eq!((v1.name.as_str(), v1.preset_version), ("dmc-cpu", 1));
    assert_eq!(
        (
            v1.method.encoder_channels,
            v1.method.hidden_dim,
            v1.method.batch_size
        ),
        (16, 128, 128)
    );
    // v2 changes only the image size, a render setting (the binary's): every field here the
    // same but the version.
    let mut v1_as_v2 = v1.clone();
    v1_as_v2.preset_version = 2;
    assert_eq!(v1_as_v2, v2);
    // v3 changes only the exploration frames, to the paper's 10000.
    assert_eq!(
        (
            v2.schedule.exploration_frames,
            v3.schedule.exploration_frames
        ),
        (2000, 10_000)
    );
    assert_eq!(
        v3.schedule.exploration_frames,
        Config::preset("dmc-medium")
            .unwrap()
            .schedule
            .exploration_frames
    );
    let mut v2_as_v3 = v2.clone();
    v2_as_v3.preset_version = 3;
    v2_as_v3.schedule.exploration_frames = 10_000;
    assert_eq!(v2_as_v3, v3);
    // A file of each version reads back as that version.
    for c in [&v1, &v2, &v3] {
        assert_eq!(&Config::from_toml(&c.to_toml()).unwrap(), c);
    }
    // Other presets have one version; unknown versions and names are refused by name.
    assert_eq!(
        Config::preset("dmc-medium@1").unwrap(),
        Config::preset("dmc-medium").unwrap()
    );
    for bad in [
        "dmc-cpu@4",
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
    refused(
        with(&[("update_every_steps", "0")]),
        "update_every_steps",
        ">= 1",
    );
    refused(
        with(&[("action_repeat", "0")]),
        "action_repeat",
        "[1, 4294967295]",
    );
    refused(
        with(&[("action_repeat", "4294967296")]),
        "action_repeat",
        "[1, 4294967295]",
    );
    refused(
        with(&[("eval_every_frames", "0")]),
        "eval_every_frames",
        ">= 1",
    );
    refused(
        with(&[("checkpoint_every_frames", "0")]),
        "checkpoint_every_frames",
        ">= 1",
    );
    refused(
        with(&[("frame_stack", "0")]),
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
    refused(with(&[("batch_size", "0")]), "batch_size", ">= 1");
    refused(with(&[("feature_dim", "0")]), "feature_dim", ">= 1");
    refused(with(&[("hidden_dim", "0")]), "hidden_dim", ">= 1");
    refused(
        with(&[("encoder_channels", "0")]),
        "encoder_channels",
        ">= 1",
    );
    refused(with(&[("num_mixtures", "0")]), "num_mixtures", ">= 1");
    refused(
        with(&[("num_target_samples", "0")]),
        "num_target_samples",
        ">= 1",
    );
    refused(
        with(&[("num_noise_levels", "1")]),
        "num_noise_levels",
        ">= 2",
    );
    refused(with(&[("replay_capacity", "0")]), "replay_capacity", ">= 1");
    refused(with(&[("nstep", "0")]), "nstep", ">= 1");
    refused(
        with(&[("time_embed_dim", "7")]),
        "time_embed_dim",
        "even and >= 4",
    );
    refused(
        with(&[("time_embed_dim", "2")]),
        "time_embed_dim",
        "even and >= 4",
    );
    refused(with(&[("shift_pad", "-1")]), "shift_pad", ">= 0");
}

#[test]
fn rates_and_scales_outside_their_interval_are_refused() {
    for lr in ["0.0", "-1e-4", "nan", "inf"] {
        refused(with(&[("lr", lr)]), "lr", "a finite number > 0");
    }
    refused(with(&[("adam_eps", "0.0")]), "adam_eps", "> 0");
    refused(with(&[("adam_beta1", "1.0")]), "adam_beta1", "in [0, 1)");
    refused(with(&[("adam_beta2", "-0.1")]), "adam_beta2", "in [0, 1)");
    refused(with(&[("tau", "1.5")]), "tau", "in [0, 1]");
    refused(with(&[("gamma", "nan")]), "gamma", "in [0, 1]");
    refused(
        with(&[("critic_init_scale", "0.0")]),
        "critic_init_scale",
        "> 0",
    );
    refused(with(&[("sigma_min", "0.0")]), "sigma_min", "> 0");
    refused(
        with(&[("sigma_max", "0.001")]),
        "sigma_max",
        "> sigma_min = 0.002",
    );
    refused(with(&[("rho", "-7.0")]), "rho", "> 0");
    refused(with(&[("sigma_data", "0.0")]), "sigma_data", "> 0");
    refused(with(&[("eta", "-0.05")]), "eta", ">= 0");
    refused(with(&[("ppe_alpha", "-2.0")]), "ppe_alpha", ">= 0");
    refused(with(&[("dormant_tau", "-0.1")]), "dormant_tau", ">= 0");
    // The edges of the ranges are allowed.
    with(&[
        ("tau", "1.0"),
        ("gamma", "0.0"),
        ("ppe_alpha", "0.0"),
        ("eta", "0.0"),
        ("adam_beta1", "0.0"),
    ])
    .validate()
    .unwrap();
}
