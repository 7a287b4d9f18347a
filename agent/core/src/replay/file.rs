//! The replay file ([`Replay::save`], [`Replay::load`]): a magic, a JSON header, the frame links
//! and the per-transition arrays, the frames, and a SHA-256 trailer over all of it.
use super::{Columns, Replay, Sampler, CHUNK};
use crate::{Error, Result};

const REPLAY_MAGIC: &[u8; 16] = b"CP3ER-REPLAY-v1\n";

/// Writer that hashes what it writes.
struct HashWriter<W: std::io::Write> {
    inner: W,
    hash: sha2::Sha256,
}

impl<W: std::io::Write> HashWriter<W> {
    fn put(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        use sha2::Digest;
        self.hash.update(bytes);
        self.inner.write_all(bytes)
    }
}

/// Reader that hashes what it reads.
struct HashReader<R: std::io::Read> {
    inner: R,
    hash: sha2::Sha256,
}

impl<R: std::io::Read> HashReader<R> {
    fn take(&mut self, buf: &mut [u8]) -> std::io::Result<()> {
        use sha2::Digest;
        self.inner.read_exact(buf)?;
        self.hash.update(&*buf);
        Ok(())
    }
    fn u64s(&mut self, n: usize) -> std::io::Result<Vec<u64>> {
        let mut b = vec![0u8; n * 8];
        self.take(&mut b)?;
        Ok(b.chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
            .collect())
    }
    fn f32s(&mut self, n: usize) -> std::io::Result<Vec<f32>> {
        let mut b = vec![0u8; n * 4];
        self.take(&mut b)?;
        Ok(b.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap_or([0; 4])))
            .collect())
    }
}

/// The frame links and the per-transition arrays of a replay file.
struct StoredTransitions {
    frame_prev: Vec<u64>,
    columns: Columns,
}

/// Frame storage of a replay file: pixel chunks or state chunks.
type StoredFrames = (Vec<Vec<u8>>, Vec<Vec<f32>>);

impl<R: std::io::Read> HashReader<R> {
    /// The magic and the JSON header, checked for consistency (errors are messages).
    fn header(&mut self) -> std::result::Result<ReplayHeader, String> {
        let io = |e: std::io::Error| format!("truncated or unreadable: {e}");
        let mut magic = [0u8; 16];
        self.take(&mut magic).map_err(io)?;
        if &magic != REPLAY_MAGIC {
            return Err("not a cp3er replay file".into());
        }
        let mut n = [0u8; 8];
        self.take(&mut n).map_err(io)?;
        let n = u64::from_le_bytes(n) as usize;
        if n > 1 << 20 {
            return Err("header too large (corrupt file)".into());
        }
        let mut hb = vec![0u8; n];
        self.take(&mut hb).map_err(io)?;
        let h: ReplayHeader =
            serde_json::from_slice(&hb).map_err(|e| format!("bad header: {e}"))?;
        let (nt, nf) = (h.transitions_stored, h.frames_stored);
        if nt > h.capacity || nf > h.frame_cap || h.frame_stack == 0 || h.capacity == 0 {
            return Err("inconsistent header (corrupt file)".into());
        }
        Ok(h)
    }

    /// The frame links and the transitions' arrays.
    fn transitions(&mut self, h: &ReplayHeader) -> std::io::Result<StoredTransitions> {
        let nt = h.transitions_stored;
        let frame_prev = self.u64s(h.frames_stored)?;
        let (obs, next_frame) = (self.u64s(nt)?, self.u64s(nt)?);
        let (oldest, next) = (self.u64s(nt)?, self.u64s(nt)?);
        let action = self.f32s(nt * h.action_dim)?;
        let (reward, discount) = (self.f32s(nt)?, self.f32s(nt)?);
        let mut flags = vec![0u8; nt];
        self.take(&mut flags)?;
        let mut ready = vec![0u8; nt];
        self.take(&mut ready)?;
        Ok(StoredTransitions {
            frame_prev,
            columns: Columns {
                obs,
                next_frame,
                oldest,
                next,
                action,
                reward,
                discount,
                flags,
                ready: ready.iter().map(|&x| x != 0).collect(),
            },
        })
    }

    /// The stored frames, into chunks of [`CHUNK`] frames.
    fn frames(&mut self, h: &ReplayHeader) -> std::io::Result<StoredFrames> {
        let fl = h.frame_len;
        let (mut pix_chunks, mut state_chunks) = (Vec::new(), Vec::new());
        for f in 0..h.frames_stored {
            let (c, o) = (f / CHUNK, f % CHUNK);
            if h.pixel_frame.is_some() {
                if pix_chunks.len() <= c {
                    pix_chunks.push(vec![0u8; CHUNK * fl]);
                }
                self.take(&mut pix_chunks[c][o * fl..(o + 1) * fl])?;
            } else {
                if state_chunks.len() <= c {
                    state_chunks.push(vec![0f32; CHUNK * fl]);
                }
                let v = self.f32s(fl)?;
                state_chunks[c][o * fl..(o + 1) * fl].copy_from_slice(&v);
            }
        }
        Ok((pix_chunks, state_chunks))
    }

    /// The SHA-256 trailer over everything read, then the end of the file.
    fn trailer(&mut self) -> std::result::Result<(), String> {
        use sha2::Digest;
        let io = |e: std::io::Error| format!("truncated or unreadable: {e}");
        let want = self.hash.clone().finalize();
        let mut got = [0u8; 32];
        self.inner.read_exact(&mut got).map_err(io)?;
        if got[..] != want[..] {
            return Err("checksum mismatch (corrupt file)".into());
        }
        let mut rest = [0u8; 1];
        if self.inner.read(&mut rest).map_err(io)? != 0 {
            return Err("trailing bytes (corrupt file)".into());
        }
        Ok(())
    }
}

#[derive(serde::Serialize, serde::Deserialize)]
struct ReplayHeader {
    capacity: usize,
    frame_cap: usize,
    frame_stack: usize,
    action_dim: usize,
    nstep: usize,
    gamma: f32,
    ppe_alpha: Option<f64>,
    pixel_frame: Option<(usize, usize, usize)>,
    frame_len: usize,
    frames_added: u64,
    added: u64,
    num_ready: usize,
    frames_stored: usize,
    transitions_stored: usize,
}

impl Replay {
    /// Writes the buffer to `path` atomically (temp file, fsync, rename), with a SHA-256
    /// trailer. Running episodes are not saved: after a load each stream starts a new episode
    /// (as after [`Replay::abandon`]).
    pub fn save(&self, path: impl AsRef<std::path::Path>) -> Result<()> {
        let path = path.as_ref();
        let io = |e| Error::io(path, e);
        let dir = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(std::path::Path::new("."));
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
        let file = std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
        let mut w = HashWriter {
            inner: std::io::BufWriter::with_capacity(1 << 22, file),
            hash: Default::default(),
        };
        let frames_stored = self.frame_prev.len();
        let header = ReplayHeader {
            capacity: self.capacity,
            frame_cap: self.frame_cap,
            frame_stack: self.frame_stack,
            action_dim: self.action_dim,
            nstep: self.nstep,
            gamma: self.gamma,
            ppe_alpha: match self.sampler {
                Sampler::Ppe { alpha } => Some(alpha),
                Sampler::Uniform => None,
            },
            pixel_frame: self.pixel_frame,
            frame_len: self.frame_len,
            frames_added: self.frames_added,
            added: self.added,
            num_ready: self.num_ready,
            frames_stored,
            transitions_stored: self.t.obs.len(),
        };
        let h = serde_json::to_vec(&header).map_err(|e| Error::Replay(e.to_string()))?;
        w.put(REPLAY_MAGIC).map_err(io)?;
        w.put(&(h.len() as u64).to_le_bytes()).map_err(io)?;
        w.put(&h).map_err(io)?;
        let u64s = |w: &mut HashWriter<_>, v: &[u64]| -> std::io::Result<()> {
            let b: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
            w.put(&b)
        };
        let f32s = |w: &mut HashWriter<_>, v: &[f32]| -> std::io::Result<()> {
            let b: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
            w.put(&b)
        };
        u64s(&mut w, &self.frame_prev).map_err(io)?;
        for v in [
            &self.t.obs,
            &self.t.next_frame,
            &self.t.oldest,
            &self.t.next,
        ] {
            u64s(&mut w, v).map_err(io)?;
        }
        for v in [&self.t.action, &self.t.reward, &self.t.discount] {
            f32s(&mut w, v).map_err(io)?;
        }
        w.put(&self.t.flags).map_err(io)?;
        let ready: Vec<u8> = self.t.ready.iter().map(|&r| r as u8).collect();
        w.put(&ready).map_err(io)?;
        let fl = self.frame_len;
        for f in 0..frames_stored {
            let (c, o) = (f / CHUNK, f % CHUNK);
            if self.pixel_frame.is_some() {
                w.put(&self.pix_chunks[c][o * fl..(o + 1) * fl])
                    .map_err(io)?;
            } else {
                f32s(&mut w, &self.state_chunks[c][o * fl..(o + 1) * fl]).map_err(io)?;
            }
        }
        use sha2::Digest;
        use std::io::Write;
        let digest = w.hash.clone().finalize();
        w.inner.write_all(&digest).map_err(io)?;
        let file = w
            .inner
            .into_inner()
            .map_err(|e| Error::io(&tmp, e.into_error()))?;
        file.sync_all().map_err(|e| Error::io(&tmp, e))?;
        std::fs::rename(&tmp, path).map_err(io)?;
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
        Ok(())
    }

    /// Reads a buffer written by [`Replay::save`], refusing a truncated or corrupt file.
    pub fn load(path: impl AsRef<std::path::Path>) -> Result<Replay> {
        let path = path.as_ref();
        let bad = |m: String| Error::Replay(format!("{}: {m}", path.display()));
        let io = |e: std::io::Error| bad(format!("truncated or unreadable: {e}"));
        let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        let mut r = HashReader {
            inner: std::io::BufReader::with_capacity(1 << 22, file),
            hash: Default::default(),
        };
        let h = r.header().map_err(bad)?;
        let t = r.transitions(&h).map_err(io)?;
        let (pix_chunks, state_chunks) = r.frames(&h).map_err(io)?;
        r.trailer().map_err(bad)?;
        // Every stored slot holds a live transition, so the ready ones are the sampleable ones.
        let num_ready = t.columns.ready.iter().filter(|&&x| x).count();
        if num_ready != h.num_ready {
            return Err(bad("inconsistent ready count (corrupt file)".into()));
        }
        Ok(Replay {
            capacity: h.capacity,
            frame_cap: h.frame_cap,
            frame_stack: h.frame_stack,
            action_dim: h.action_dim,
            nstep: h.nstep,
            gamma: h.gamma,
            sampler: match h.ppe_alpha {
                Some(alpha) => Sampler::Ppe { alpha },
                None => Sampler::Uniform,
            },
            pixel_frame: h.pixel_frame,
            frame_len: h.frame_len,
            pix_chunks,
            state_chunks,
            frame_prev: t.frame_prev,
            frames_added: h.frames_added,
            t: t.columns,
            added: h.added,
            num_ready,
            streams: Vec::new(),
        })
    }
}
