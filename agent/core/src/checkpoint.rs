//! Checkpoints: everything needed to continue training exactly (weights, target weights, Adam
//! moments and step counts, update counter, RNG state, config) in one safetensors file, written
//! atomically (temp file, fsync, rename) with a SHA-256 of the payload in its metadata.
use safetensors::tensor::{Dtype, TensorView};
use sha2::{Digest, Sha256};
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::Path;
use tch::{Device, Kind, Tensor};

use crate::adam::Adam;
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

/// A training state on its way to a checkpoint file: named tensors and string metadata.
pub(crate) struct StateWriter {
    tensors: Vec<(String, Tensor)>,
    meta: BTreeMap<String, String>,
}

impl StateWriter {
    /// A state of format `format` holding the agent's `weights` (named as `named_weights`).
    pub(crate) fn new(format: &str, weights: Vec<(String, Tensor)>) -> StateWriter {
        let mut meta = BTreeMap::new();
        meta.insert("format".into(), format.into());
        StateWriter {
            tensors: weights,
            meta,
        }
    }

    /// Adam's moments as `adam.<name>.m.<param>` / `.v.<param>` and its step count.
    pub(crate) fn adam(&mut self, name: &str, opt: &Adam) {
        for (i, (p, _)) in opt.params.iter().enumerate() {
            self.tensors
                .push((format!("adam.{name}.m.{p}"), opt.m[i].shallow_clone()));
            self.tensors
                .push((format!("adam.{name}.v.{p}"), opt.v[i].shallow_clone()));
        }
        self.meta(&format!("adam.{name}.step"), opt.step);
    }

    /// One metadata entry.
    pub(crate) fn meta(&mut self, key: &str, value: impl ToString) {
        self.meta.insert(key.into(), value.to_string());
    }

    /// What every agent saves: config, observation spec, action dim, update counters, RNG and
    /// the caller's `extra`.
    pub(crate) fn common(&mut self, c: &Common, rng: &noise::AgentRng, extra: &serde_json::Value) {
        // An ObsSpec of options and integers always serializes.
        let spec = serde_json::to_string(&c.spec).unwrap_or_default();
        self.meta("config", c.cfg.to_toml());
        self.meta("obs_spec", spec);
        self.meta("action_dim", c.action_dim);
        self.meta("updates", c.updates);
        self.meta("skipped_in_a_row", c.skipped_in_a_row);
        self.meta("rng", noise::rng_state(rng));
        self.meta("extra", extra);
    }

    /// Writes the state to `path` atomically ([`write_file`]).
    pub(crate) fn write(self, path: &Path) -> Result<()> {
        write_file(path, &self.tensors, self.meta)
    }
}

/// The fields both agents' checkpoints share.
pub(crate) struct Common {
    pub cfg: Config,
    pub spec: ObsSpec,
    pub action_dim: usize,
    pub updates: u64,
    pub skipped_in_a_row: u64,
}

/// A checkpoint file read back and checked ([`read_file`]), of a known format.
pub(crate) struct StateReader<'a> {
    path: &'a Path,
    tensors: HashMap<String, Tensor>,
    meta: BTreeMap<String, String>,
}

impl<'a> StateReader<'a> {
    /// Reads `path`, refusing a file of another format than `format`.
    pub(crate) fn open(path: &'a Path, format: &str) -> Result<StateReader<'a>> {
        let (tensors, meta) = read_file(path)?;
        let r = StateReader {
            path,
            tensors,
            meta,
        };
        let got = r.get("format")?;
        if got != format {
            return Err(err(path, format!("format {got:?}, expected {format}")));
        }
        Ok(r)
    }

    /// A metadata entry.
    pub(crate) fn get(&self, k: &str) -> Result<&str> {
        self.meta
            .get(k)
            .map(String::as_str)
            .ok_or_else(|| err(self.path, format!("metadata {k} missing")))
    }

    /// A metadata entry that is a number.
    pub(crate) fn num(&self, k: &str) -> Result<u64> {
        self.get(k)?
            .parse()
            .map_err(|_| err(self.path, format!("metadata {k} is not a number")))
    }

    /// The config, observation spec, action dim and update counters.
    pub(crate) fn common(&self) -> Result<Common> {
        let spec = serde_json::from_str(self.get("obs_spec")?)
            .map_err(|e| err(self.path, e.to_string()))?;
        Ok(Common {
            cfg: Config::from_toml(self.get("config")?)?,
            spec,
            action_dim: self.num("action_dim")? as usize,
            updates: self.num("updates")?,
            skipped_in_a_row: self.num("skipped_in_a_row")?,
        })
    }

    /// Copies tensor `name` into `dst`, which must have its shape.
    fn fetch(&self, name: &str, dst: &Tensor) -> Result<()> {
        let src = self
            .tensors
            .get(name)
            .ok_or_else(|| err(self.path, format!("tensor {name} missing")))?;
        if src.size() != dst.size() {
            let msg = format!(
                "tensor {name}: shape {:?}, expected {:?}",
                src.size(),
                dst.size()
            );
            return Err(err(self.path, msg));
        }
        tch::no_grad(|| dst.shallow_clone().copy_(src));
        Ok(())
    }

    /// Copies every saved weight into the agent's (named as `named_weights`).
    pub(crate) fn weights(&self, named: Vec<(String, Tensor)>) -> Result<()> {
        for (name, t) in named {
            self.fetch(&name, &t)?;
        }
        Ok(())
    }

    /// Restores an optimizer saved by [`StateWriter::adam`].
    pub(crate) fn adam(&self, name: &str, opt: &mut Adam) -> Result<()> {
        for (i, (p, _)) in opt.params.iter().enumerate() {
            self.fetch(&format!("adam.{name}.m.{p}"), &opt.m[i])?;
            self.fetch(&format!("adam.{name}.v.{p}"), &opt.v[i])?;
        }
        opt.step = self.num(&format!("adam.{name}.step"))?;
        Ok(())
    }

    /// The agent's RNG.
    pub(crate) fn rng(&self) -> Result<noise::AgentRng> {
        noise::rng_from_state(self.get("rng")?).ok_or_else(|| err(self.path, "bad rng state"))
    }

    /// The caller's `extra` value.
    pub(crate) fn extra(&self) -> Result<serde_json::Value> {
        serde_json::from_str(self.get("extra")?).map_err(|e| err(self.path, e.to_string()))
    }
}

impl Agent {
    /// Saves everything needed to continue training exactly, plus the caller's `extra` (the
    /// loop's counters), atomically to `path`.
    pub fn save(&self, path: impl AsRef<Path>, extra: &serde_json::Value) -> Result<()> {
        let mut w = StateWriter::new(FORMAT, self.named_weights());
        w.adam("encoder", &self.enc_opt);
        w.adam("critic", &self.critic_opt);
        w.adam("actor", &self.actor_opt);
        w.common(&self.common(), &self.rng, extra);
        w.meta("kind", format!("{:?}", self.kind));
        w.meta("skipped", self.skipped);
        w.write(path.as_ref())
    }

    /// Loads a checkpoint written by [`Agent::save`] onto `device`; returns the agent and the
    /// `extra` value saved with it.
    pub fn load(path: impl AsRef<Path>, device: Device) -> Result<(Agent, serde_json::Value)> {
        let r = StateReader::open(path.as_ref(), FORMAT)?;
        let c = r.common()?;
        let mut agent = Agent::new(&c.cfg, c.spec, c.action_dim, device, 0)?;
        if r.get("kind")? == "Double" {
            agent.set_kind(Kind::Double);
        }
        r.weights(agent.named_weights())?;
        r.adam("encoder", &mut agent.enc_opt)?;
        r.adam("critic", &mut agent.critic_opt)?;
        r.adam("actor", &mut agent.actor_opt)?;
        agent.updates = c.updates;
        agent.skipped = r.num("skipped")?;
        agent.skipped_in_a_row = c.skipped_in_a_row;
        agent.rng = r.rng()?;
        Ok((agent, r.extra()?))
    }

    fn common(&self) -> Common {
        Common {
            cfg: self.cfg.clone(),
            spec: self.spec,
            action_dim: self.action_dim,
            updates: self.updates,
            skipped_in_a_row: self.skipped_in_a_row,
        }
    }
}
