//! Checkpoints: everything needed to continue training exactly (weights, target weights, Adam
//! moments and step counts, update counter, RNG state, config) in one safetensors file, written
//! atomically (temp file, fsync, rename) with a SHA-256 of the payload in its metadata.
use safetensors::tensor::{Dtype, TensorView};
use sha2::{Digest, Sha256};
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::Path;
use tch::{Device, Kind, Tensor};

use crate::agent::Agent;
use crate::{noise, Config, Error, ObsSpec, Result};

const FORMAT: &str = "cp3er-agent-checkpoint-v1";

fn err(path: &Path, msg: impl Into<String>) -> Error {
    Error::Checkpoint {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

fn dtype_of(k: Kind) -> Option<Dtype> {
    match k {
        Kind::Float => Some(Dtype::F32),
        Kind::Double => Some(Dtype::F64),
        Kind::Int64 => Some(Dtype::I64),
        Kind::Uint8 => Some(Dtype::U8),
        _ => None,
    }
}

fn kind_of(d: Dtype) -> Option<Kind> {
    match d {
        Dtype::F32 => Some(Kind::Float),
        Dtype::F64 => Some(Kind::Double),
        Dtype::I64 => Some(Kind::Int64),
        Dtype::U8 => Some(Kind::Uint8),
        _ => None,
    }
}

/// SHA-256 over the metadata (but its own key) and every tensor's name, dtype, shape and bytes.
fn digest(
    meta: &BTreeMap<String, String>,
    tensors: &BTreeMap<String, (Dtype, Vec<usize>, &[u8])>,
) -> String {
    let mut h = Sha256::new();
    for (k, v) in meta.iter().filter(|(k, _)| k.as_str() != "sha256") {
        h.update((k.len() as u64).to_le_bytes());
        h.update(k.as_bytes());
        h.update((v.len() as u64).to_le_bytes());
        h.update(v.as_bytes());
    }
    for (name, (dt, shape, data)) in tensors {
        h.update((name.len() as u64).to_le_bytes());
        h.update(name.as_bytes());
        h.update(format!("{dt:?}{shape:?}").as_bytes());
        h.update((data.len() as u64).to_le_bytes());
        h.update(data);
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// Writes `tensors` and `meta` to `path` atomically, adding the `sha256` key.
pub fn write_file(
    path: &Path,
    tensors: &[(String, Tensor)],
    mut meta: BTreeMap<String, String>,
) -> Result<()> {
    let mut owned: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        let t = t.detach().to_device(Device::Cpu).contiguous();
        let dt = dtype_of(t.kind())
            .ok_or_else(|| err(path, format!("{name}: unsupported kind {:?}", t.kind())))?;
        let numel = t.numel();
        let mut buf = vec![0u8; numel * t.kind().elt_size_in_bytes()];
        t.f_copy_data_u8(&mut buf, numel)?;
        let shape = t.size().iter().map(|&d| d as usize).collect();
        owned.push((name.clone(), dt, shape, buf));
    }
    let index: BTreeMap<String, (Dtype, Vec<usize>, &[u8])> = owned
        .iter()
        .map(|(n, d, s, b)| (n.clone(), (*d, s.clone(), b.as_slice())))
        .collect();
    meta.insert("sha256".into(), digest(&meta, &index));
    let views: Vec<(String, TensorView)> = owned
        .iter()
        .map(|(n, d, s, b)| TensorView::new(*d, s.clone(), b).map(|v| (n.clone(), v)))
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| err(path, e.to_string()))?;
    let meta: HashMap<String, String> = meta.into_iter().collect();
    let bytes = safetensors::serialize(views, Some(meta)).map_err(|e| err(path, e.to_string()))?;

    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .ok_or_else(|| err(path, "not a file path"))?
        .to_string_lossy();
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    {
        let mut f = std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
        f.write_all(&bytes).map_err(|e| Error::io(&tmp, e))?;
        f.sync_all().map_err(|e| Error::io(&tmp, e))?;
    }
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))?;
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Reads a file written by [`write_file`], refusing it if truncated, corrupt or unchecksummed.
pub fn read_file(path: &Path) -> Result<(HashMap<String, Tensor>, BTreeMap<String, String>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| {
        err(
            path,
            format!("not a readable safetensors file (truncated or corrupt?): {e}"),
        )
    })?;
    let (_, md) =
        safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| err(path, e.to_string()))?;
    let meta: BTreeMap<String, String> = md
        .metadata()
        .clone()
        .unwrap_or_default()
        .into_iter()
        .collect();
    let want = meta
        .get("sha256")
        .ok_or_else(|| err(path, "no sha256 in the metadata"))?;
    let mut index = BTreeMap::new();
    for (name, v) in st.tensors() {
        index.insert(name, (v.dtype(), v.shape().to_vec(), v.data()));
    }
    let got = digest(&meta, &index);
    if &got != want {
        return Err(err(
            path,
            format!("checksum mismatch (corrupt file): stored {want}, computed {got}"),
        ));
    }
    let mut out = HashMap::new();
    for (name, (dt, shape, data)) in index {
        let kind =
            kind_of(dt).ok_or_else(|| err(path, format!("{name}: unsupported dtype {dt:?}")))?;
        let shape: Vec<i64> = shape.iter().map(|&d| d as i64).collect();
        out.insert(name, Tensor::f_from_data_size(data, &shape, kind)?);
    }
    Ok((out, meta))
}

impl Agent {
    /// Saves everything needed to continue training exactly, plus the caller's `extra` (the
    /// loop's counters), atomically to `path`.
    pub fn save(&self, path: impl AsRef<Path>, extra: &serde_json::Value) -> Result<()> {
        let path = path.as_ref();
        let mut tensors = self.named_weights();
        let mut meta = BTreeMap::new();
        for (name, opt) in [
            ("encoder", &self.enc_opt),
            ("critic", &self.critic_opt),
            ("actor", &self.actor_opt),
        ] {
            for (i, (pname, _)) in opt.params.iter().enumerate() {
                tensors.push((format!("adam.{name}.m.{pname}"), opt.m[i].shallow_clone()));
                tensors.push((format!("adam.{name}.v.{pname}"), opt.v[i].shallow_clone()));
            }
            meta.insert(format!("adam.{name}.step"), opt.step.to_string());
        }
        let spec = serde_json::to_string(&self.spec).map_err(|e| err(path, e.to_string()))?;
        meta.insert("format".into(), FORMAT.into());
        meta.insert("config".into(), self.cfg.to_toml());
        meta.insert("obs_spec".into(), spec);
        meta.insert("action_dim".into(), self.action_dim.to_string());
        meta.insert("kind".into(), format!("{:?}", self.kind));
        meta.insert("updates".into(), self.updates.to_string());
        meta.insert("skipped".into(), self.skipped.to_string());
        meta.insert("skipped_in_a_row".into(), self.skipped_in_a_row.to_string());
        meta.insert("rng".into(), noise::rng_state(&self.rng));
        meta.insert("extra".into(), extra.to_string());
        write_file(path, &tensors, meta)
    }

    /// Loads a checkpoint written by [`Agent::save`] onto `device`; returns the agent and the
    /// `extra` value saved with it.
    pub fn load(path: impl AsRef<Path>, device: Device) -> Result<(Agent, serde_json::Value)> {
        let path = path.as_ref();
        let (tensors, meta) = read_file(path)?;
        let get = |k: &str| {
            meta.get(k)
                .ok_or_else(|| err(path, format!("metadata {k} missing")))
        };
        let num = |k: &str| -> Result<u64> {
            get(k)?
                .parse()
                .map_err(|_| err(path, format!("metadata {k} is not a number")))
        };
        if get("format")? != FORMAT {
            return Err(err(
                path,
                format!("format {:?}, expected {FORMAT}", get("format")?),
            ));
        }
        let cfg = Config::from_toml(get("config")?)?;
        let spec: ObsSpec =
            serde_json::from_str(get("obs_spec")?).map_err(|e| err(path, e.to_string()))?;
        let action_dim = num("action_dim")? as usize;
        let mut agent = Agent::new(&cfg, spec, action_dim, device, 0)?;
        if get("kind")? == "Double" {
            agent.set_kind(Kind::Double);
        }
        let fetch = |name: &str, dst: &Tensor| -> Result<()> {
            let src = tensors
                .get(name)
                .ok_or_else(|| err(path, format!("tensor {name} missing")))?;
            if src.size() != dst.size() {
                return Err(err(
                    path,
                    format!(
                        "tensor {name}: shape {:?}, expected {:?}",
                        src.size(),
                        dst.size()
                    ),
                ));
            }
            let mut d = dst.shallow_clone();
            tch::no_grad(|| d.copy_(src));
            Ok(())
        };
        for (name, t) in agent.named_weights() {
            fetch(&name, &t)?;
        }
        for (oname, opt) in [
            ("encoder", &mut agent.enc_opt),
            ("critic", &mut agent.critic_opt),
            ("actor", &mut agent.actor_opt),
        ] {
            for (i, (pname, _)) in opt.params.iter().enumerate() {
                fetch(&format!("adam.{oname}.m.{pname}"), &opt.m[i])?;
                fetch(&format!("adam.{oname}.v.{pname}"), &opt.v[i])?;
            }
            opt.step = num(&format!("adam.{oname}.step"))?;
        }
        agent.updates = num("updates")?;
        agent.skipped = num("skipped")?;
        agent.skipped_in_a_row = num("skipped_in_a_row")?;
        agent.rng = noise::rng_from_state(get("rng")?).ok_or_else(|| err(path, "bad rng state"))?;
        let extra = serde_json::from_str(get("extra")?).map_err(|e| err(path, e.to_string()))?;
        Ok((agent, extra))
    }
}
