//! Checkpoints written by earlier code still load, and saving them again writes the same
//! tensors and metadata keys: the fixtures (tiny state agents after two updates, a few KB each)
//! were written by the code before the shared checkpoint module (commit bcc5a4c's format).
use cp3er_agent::checkpoint::read_file;
use cp3er_agent::{load_algorithm, Agent, DrqV2};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use tch::Device;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// A fresh temporary path for a re-saved checkpoint.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("cp3er-compat-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// The re-saved file holds the fixture's tensors (names, shapes, values) and metadata keys, and
/// the same values for every key but the checksum and the config text (which may gain fields).
fn same_content(old: &Path, new: &Path) {
    let (ot, om) = read_file(old).unwrap();
    let (nt, nm) = read_file(new).unwrap();
    let names = |t: &std::collections::HashMap<String, tch::Tensor>| {
        t.keys().cloned().collect::<BTreeSet<_>>()
    };
    assert_eq!(names(&ot), names(&nt));
    for (n, t) in &ot {
        assert_eq!(t.size(), nt[n].size(), "{n}");
        assert!(t.equal(&nt[n]), "{n}: values differ");
    }
    assert_eq!(
        om.keys().collect::<BTreeSet<_>>(),
        nm.keys().collect::<BTreeSet<_>>()
    );
    for (k, v) in &om {
        if k != "sha256" && k != "config" {
            assert_eq!(v, &nm[k], "metadata {k}");
        }
    }
}

#[test]
fn an_old_cp3er_checkpoint_loads_and_saves_the_same() {
    let old = fixture("cp3er-v1.safetensors");
    let (a, extra) = Agent::load(&old, Device::Cpu).unwrap();
    assert_eq!(a.num_updates(), 2);
    assert_eq!(extra["frame"], 12);
    let new = scratch("cp3er.safetensors");
    a.save(&new, &extra).unwrap();
    same_content(&old, &new);
    let (b, _) = load_algorithm(&old, Device::Cpu).unwrap();
    assert_eq!(b.config().algo, cp3er_agent::Algo::Cp3er);
}

#[test]
fn an_old_drqv2_checkpoint_loads_and_saves_the_same() {
    let old = fixture("drqv2-v1.safetensors");
    let (a, extra) = DrqV2::load(&old, Device::Cpu).unwrap();
    assert_eq!(a.num_updates(), 2);
    assert_eq!(extra["frame"], 12);
    let new = scratch("drqv2.safetensors");
    a.save(&new, &extra).unwrap();
    same_content(&old, &new);
    let (b, _) = load_algorithm(&old, Device::Cpu).unwrap();
    assert_eq!(b.config().algo, cp3er_agent::Algo::Drqv2);
}
