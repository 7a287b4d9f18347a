//! Replay for many interleaved environment streams, with n-step returns exact across episode
//! ends and prioritized proximal experience (PPE, eq. 8) or uniform sampling.
//!
//! Each frame is stored once: a transition keeps the sequence number of the newest frame of its
//! observation, each frame links to the previous frame of its episode, and stacks are rebuilt at
//! sample time (the server's rule: at a reset the first frame repeated, then one frame shifted in
//! per step, oldest first). Memory per transition is about one frame plus scalars.
use rand::Rng;
use std::collections::VecDeque;
use tch::{Device, Kind, Tensor};

use crate::{Error, ObsSpec, Result};

/// How transitions are drawn.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Sampler {
    /// PPE (eq. 8): weight beta(dt) = 1 / (1 + exp(2 alpha - 2 alpha |B| / dt)), dt = transitions
    /// added since this one (the newest has dt = 1), |B| = capacity.
    Ppe { alpha: f64 },
    /// Every sampleable transition equally likely.
    Uniform,
}

/// PPE weight beta(dt) of eq. 8 for a buffer of `capacity`.
pub fn ppe_weight(dt: u64, capacity: usize, alpha: f64) -> f64 {
    1.0 / (1.0 + (2.0 * alpha - 2.0 * alpha * capacity as f64 / dt as f64).exp())
}

/// One observation as the server sends it: the full stack of pixels [3*stack, H, W] and/or a
/// state vector.
#[derive(Clone, Copy, Debug, Default)]
pub struct ObsRef<'a> {
    pub pixels: Option<&'a [u8]>,
    pub state: Option<&'a [f32]>,
}

/// A sampled mini-batch, on the CPU.
#[derive(Debug)]
pub struct Batch {
    /// uint8 [B, C, H, W] pixels, or f32 [B, D] states.
    pub obs: Tensor,
    /// f32 [B, A].
    pub action: Tensor,
    /// f32 [B, 1]: the n-step return sum_i gamma^i prod_{j<i} d_j r_i.
    pub reward: Tensor,
    /// f32 [B, 1]: gamma^m times the product of the env discounts over the m steps taken (0
    /// past a terminal).
    pub discount: Tensor,
    /// Same layout as `obs`: the observation m steps later.
    pub next_obs: Tensor,
}

const NONE: u64 = u64::MAX;
const TERMINATED: u8 = 1;
const TRUNCATED: u8 = 2;
/// Frames per storage chunk, allocated on demand so memory follows the fill.
const CHUNK: usize = 1024;

#[derive(Debug)]
struct Stream {
    /// Frame sequence numbers of the current observation's stack, oldest first.
    stack: VecDeque<u64>,
    /// The last transition of the running episode.
    last: u64,
    /// Transitions of the running episode whose n-step window is not yet complete, as
    /// (sequence number, step index in the episode).
    pending: VecDeque<(u64, u64)>,
    /// Transitions pushed in the running episode.
    steps: u64,
}

/// Multi-stream n-step replay. See the module doc.
#[derive(Debug)]
pub struct Replay {
    capacity: usize,
    frame_cap: usize,
    frame_stack: usize,
    action_dim: usize,
    nstep: usize,
    gamma: f32,
    sampler: Sampler,
    /// (channels per frame, H, W) in pixel mode.
    pixel_frame: Option<(usize, usize, usize)>,
    /// Bytes per frame (pixel mode) or floats per state (state mode).
    frame_len: usize,
    pix_chunks: Vec<Vec<u8>>,
    state_chunks: Vec<Vec<f32>>,
    frame_prev: Vec<u64>,
    frames_added: u64,
    t_obs: Vec<u64>,
    t_next_frame: Vec<u64>,
    t_oldest: Vec<u64>,
    t_next: Vec<u64>,
    t_action: Vec<f32>,
    t_reward: Vec<f32>,
    t_discount: Vec<f32>,
    t_flags: Vec<u8>,
    t_ready: Vec<bool>,
    added: u64,
    num_ready: usize,
    streams: Vec<Option<Stream>>,
}

impl Replay {
    /// A buffer of `capacity` transitions for observations of `spec` (pixels stacked
    /// `frame_stack` deep; in state mode the vector is stored whole and not stacked).
    pub fn new(
        capacity: usize,
        spec: ObsSpec,
        frame_stack: usize,
        action_dim: usize,
        nstep: usize,
        gamma: f64,
        sampler: Sampler,
    ) -> Result<Replay> {
        if capacity == 0 || nstep == 0 || frame_stack == 0 {
            return Err(Error::Replay(
                "capacity, nstep and frame_stack must be > 0".into(),
            ));
        }
        let (pixel_frame, frame_len, stack) = match (spec.pixels, spec.state_dim) {
            (Some((c, h, w)), _) => {
                if c % frame_stack != 0 {
                    return Err(Error::ObsSpec(format!(
                        "{c} channels not divisible by stack {frame_stack}"
                    )));
                }
                (
                    Some((c / frame_stack, h, w)),
                    c / frame_stack * h * w,
                    frame_stack,
                )
            }
            (None, Some(d)) => (None, d, 1),
            (None, None) => return Err(Error::ObsSpec("neither pixels nor state".into())),
        };
        // Frames: one per transition plus one per episode start; 2% + 64 spare slots cover
        // episodes of 50+ steps. With shorter episodes the oldest transitions lose their first
        // frames early and are skipped by the sampler.
        let frame_cap = capacity + capacity / 50 + 64;
        Ok(Replay {
            capacity,
            frame_cap,
            frame_stack: stack,
            action_dim,
            nstep,
            gamma: gamma as f32,
            sampler,
            pixel_frame,
            frame_len,
            pix_chunks: Vec::new(),
            state_chunks: Vec::new(),
            frame_prev: Vec::new(),
            frames_added: 0,
            t_obs: Vec::new(),
            t_next_frame: Vec::new(),
            t_oldest: Vec::new(),
            t_next: Vec::new(),
            t_action: Vec::new(),
            t_reward: Vec::new(),
            t_discount: Vec::new(),
            t_flags: Vec::new(),
            t_ready: Vec::new(),
            added: 0,
            num_ready: 0,
            streams: Vec::new(),
        })
    }

    /// Transitions held (at most the capacity).
    pub fn len(&self) -> usize {
        (self.added as usize).min(self.capacity)
    }

    /// True when nothing has been pushed.
    pub fn is_empty(&self) -> bool {
        self.added == 0
    }

    /// Transitions that can be sampled now (n-step window complete, still held).
    pub fn num_sampleable(&self) -> usize {
        self.num_ready
    }

    /// Transitions pushed since creation.
    pub fn total_added(&self) -> u64 {
        self.added
    }

    /// Bytes of one stored frame.
    pub fn frame_bytes(&self) -> usize {
        match self.pixel_frame {
            Some(_) => self.frame_len,
            None => self.frame_len * 4,
        }
    }

    /// Stores the newest frame of `obs`, linked to `prev` (or to itself at an episode start).
    fn add_frame(&mut self, obs: ObsRef, prev: Option<u64>) -> Result<u64> {
        let seq = self.frames_added;
        let slot = (seq % self.frame_cap as u64) as usize;
        let (chunk, off) = (slot / CHUNK, slot % CHUNK);
        match self.pixel_frame {
            Some(_) => {
                let px = obs
                    .pixels
                    .ok_or_else(|| Error::Replay("pixel observation missing".into()))?;
                let want = self.frame_len * self.frame_stack;
                if px.len() != want {
                    return Err(Error::Replay(format!(
                        "pixels of {} bytes, expected {want}",
                        px.len()
                    )));
                }
                while self.pix_chunks.len() <= chunk {
                    self.pix_chunks.push(vec![0u8; CHUNK * self.frame_len]);
                }
                let newest = &px[(self.frame_stack - 1) * self.frame_len..];
                self.pix_chunks[chunk][off * self.frame_len..(off + 1) * self.frame_len]
                    .copy_from_slice(newest);
            }
            None => {
                let st = obs
                    .state
                    .ok_or_else(|| Error::Replay("state observation missing".into()))?;
                if st.len() != self.frame_len {
                    return Err(Error::Replay(format!(
                        "state of {} floats, expected {}",
                        st.len(),
                        self.frame_len
                    )));
                }
                while self.state_chunks.len() <= chunk {
                    self.state_chunks.push(vec![0f32; CHUNK * self.frame_len]);
                }
                self.state_chunks[chunk][off * self.frame_len..(off + 1) * self.frame_len]
                    .copy_from_slice(st);
            }
        }
        if self.frame_prev.len() <= slot {
            self.frame_prev.resize(slot + 1, NONE);
        }
        self.frame_prev[slot] = prev.unwrap_or(seq);
        self.frames_added += 1;
        Ok(seq)
    }

    fn stream_mut(&mut self, stream: usize) -> Result<&mut Stream> {
        self.streams
            .get_mut(stream)
            .and_then(|s| s.as_mut())
            .ok_or_else(|| Error::Replay(format!("stream {stream} has no running episode")))
    }

    /// Begins an episode on `stream` with its first observation (a running one is abandoned).
    pub fn start_episode(&mut self, stream: usize, first_obs: ObsRef) -> Result<()> {
        self.abandon(stream);
        let f = self.add_frame(first_obs, None)?;
        if self.streams.len() <= stream {
            self.streams.resize_with(stream + 1, || None);
        }
        let stack = std::iter::repeat_n(f, self.frame_stack).collect();
        self.streams[stream] = Some(Stream {
            stack,
            last: NONE,
            pending: VecDeque::new(),
            steps: 0,
        });
        Ok(())
    }

    /// Adds the transition (obs, action, reward, discount, next_obs) of `stream`. After
    /// `terminated` (no bootstrap) or `truncated` (bootstrap from `next_obs`) the episode is over.
    #[allow(clippy::too_many_arguments)]
    pub fn push(
        &mut self,
        stream: usize,
        action: &[f32],
        reward: f32,
        discount: f32,
        next_obs: ObsRef,
        terminated: bool,
        truncated: bool,
    ) -> Result<()> {
        if action.len() != self.action_dim {
            return Err(Error::Replay(format!(
                "action of {} values, expected {}",
                action.len(),
                self.action_dim
            )));
        }
        let (obs_frame, oldest) = {
            let s = self.stream_mut(stream)?;
            (
                *s.stack.back().unwrap_or(&NONE),
                *s.stack.front().unwrap_or(&NONE),
            )
        };
        let next_frame = self.add_frame(next_obs, Some(obs_frame))?;
        let seq = self.added;
        let slot = (seq % self.capacity as u64) as usize;
        if slot == self.t_obs.len() {
            self.t_obs.push(0);
            self.t_next_frame.push(0);
            self.t_oldest.push(0);
            self.t_next.push(NONE);
            self.t_action
                .extend(std::iter::repeat_n(0.0, self.action_dim));
            self.t_reward.push(0.0);
            self.t_discount.push(0.0);
            self.t_flags.push(0);
            self.t_ready.push(false);
        } else if self.t_ready[slot] {
            self.num_ready -= 1;
        }
        self.t_obs[slot] = obs_frame;
        self.t_next_frame[slot] = next_frame;
        self.t_oldest[slot] = oldest;
        self.t_next[slot] = NONE;
        self.t_action[slot * self.action_dim..(slot + 1) * self.action_dim].copy_from_slice(action);
        self.t_reward[slot] = reward;
        self.t_discount[slot] = if terminated { 0.0 } else { discount };
        self.t_flags[slot] = if terminated {
            TERMINATED
        } else if truncated {
            TRUNCATED
        } else {
            0
        };
        self.t_ready[slot] = false;
        self.added += 1;

        let nstep = self.nstep;
        let cap = self.capacity as u64;
        let s = self.stream_mut(stream)?;
        let prev = s.last;
        s.last = seq;
        s.stack.pop_front();
        s.stack.push_back(next_frame);
        s.pending.push_back((seq, s.steps));
        s.steps += 1;
        let ended = terminated || truncated;
        let mut now_ready = Vec::new();
        while let Some(&(p, j)) = s.pending.front() {
            if ended || s.steps - j >= nstep as u64 {
                now_ready.push(p);
                s.pending.pop_front();
            } else {
                break;
            }
        }
        if ended {
            self.streams[stream] = None;
        }
        if prev != NONE && prev + cap > seq {
            self.t_next[(prev % cap) as usize] = seq;
        }
        for p in now_ready {
            if p + cap >= self.added {
                self.t_ready[(p % cap) as usize] = true;
                self.num_ready += 1;
            }
        }
        Ok(())
    }

    /// Ends `stream`'s running episode without a final step (its server died): transitions
    /// whose n-step window cannot be completed are never sampled.
    pub fn abandon(&mut self, stream: usize) {
        if let Some(slot) = self.streams.get_mut(stream) {
            *slot = None;
        }
    }

    fn live(&self, seq: u64) -> bool {
        seq < self.added && seq + self.capacity as u64 >= self.added
    }

    fn sampleable(&self, seq: u64) -> bool {
        let slot = (seq % self.capacity as u64) as usize;
        self.live(seq)
            && self.t_ready[slot]
            && self.t_oldest[slot] + self.frame_cap as u64 >= self.frames_added
    }

    /// Draws one sampleable transition by rejection: uniform over the held ones, accepted with
    /// probability beta(dt) / beta(1) under PPE (exact since beta >= 0.5 inside the buffer).
    fn draw<R: Rng + ?Sized>(&self, rng: &mut R) -> Result<u64> {
        let n = self.len() as u64;
        let first = self.added - n;
        let beta1 = match self.sampler {
            Sampler::Ppe { alpha } => ppe_weight(1, self.capacity, alpha),
            Sampler::Uniform => 1.0,
        };
        for _ in 0..1_000_000 {
            let seq = first + rng.random_range(0..n);
            if !self.sampleable(seq) {
                continue;
            }
            match self.sampler {
                Sampler::Uniform => return Ok(seq),
                Sampler::Ppe { alpha } => {
                    let w = ppe_weight(self.added - seq, self.capacity, alpha) / beta1;
                    if rng.random::<f64>() < w {
                        return Ok(seq);
                    }
                }
            }
        }
        Err(Error::Replay("no sampleable transition found".into()))
    }

    /// Writes the stack whose newest frame is `f` into `out` (pixels) or the state.
    fn write_obs(&self, f: u64, out_px: &mut [u8], out_st: &mut [f32]) {
        let mut seqs = vec![f; self.frame_stack];
        for i in (0..self.frame_stack - 1).rev() {
            seqs[i] = self.frame_prev[(seqs[i + 1] % self.frame_cap as u64) as usize];
        }
        let fl = self.frame_len;
        for (i, &s) in seqs.iter().enumerate() {
            let slot = (s % self.frame_cap as u64) as usize;
            let (c, o) = (slot / CHUNK, slot % CHUNK);
            if self.pixel_frame.is_some() {
                out_px[i * fl..(i + 1) * fl]
                    .copy_from_slice(&self.pix_chunks[c][o * fl..(o + 1) * fl]);
            } else {
                out_st.copy_from_slice(&self.state_chunks[c][o * fl..(o + 1) * fl]);
            }
        }
    }

    /// Writes the obs and next-obs stacks of `frames` into `o` and `n` (one row per entry),
    /// on several threads when the batch is large (the copy dominates sampling).
    fn write_stacks<T: Send>(
        &self,
        frames: &[(u64, u64)],
        o: &mut [T],
        n: &mut [T],
        write: impl Fn(&Replay, u64, &mut [T]) + Sync,
    ) {
        let b = frames.len().max(1);
        let per = o.len() / b;
        let bytes = std::mem::size_of_val(o);
        let threads = if bytes >= 1 << 21 {
            std::thread::available_parallelism()
                .map(|t| t.get())
                .unwrap_or(1)
                .min(8)
        } else {
            1
        };
        let rows = b.div_ceil(threads);
        let job = |fc: &[(u64, u64)], oc: &mut [T], nc: &mut [T]| {
            for (i, &(of, nf)) in fc.iter().enumerate() {
                write(self, of, &mut oc[i * per..(i + 1) * per]);
                write(self, nf, &mut nc[i * per..(i + 1) * per]);
            }
        };
        if threads == 1 {
            job(frames, o, n);
            return;
        }
        std::thread::scope(|sc| {
            let parts = frames
                .chunks(rows)
                .zip(o.chunks_mut(rows * per))
                .zip(n.chunks_mut(rows * per));
            for ((fc, oc), nc) in parts {
                let job = &job;
                sc.spawn(move || job(fc, oc, nc));
            }
        });
    }

    /// n-step return of the transition `seq`: (return, discount, newest frame of next_obs).
    fn nstep_of(&self, seq: u64) -> (f32, f32, u64) {
        let cap = self.capacity as u64;
        let (mut ret, mut disc) = (0f32, 1f32);
        let mut cur = seq;
        let mut next_frame = NONE;
        for i in 0..self.nstep {
            let slot = (cur % cap) as usize;
            ret += disc * self.t_reward[slot];
            disc *= self.gamma * self.t_discount[slot];
            next_frame = self.t_next_frame[slot];
            let flags = self.t_flags[slot];
            if flags & TERMINATED != 0 {
                disc = 0.0;
                break;
            }
            if flags & TRUNCATED != 0 || i + 1 == self.nstep || self.t_next[slot] == NONE {
                break;
            }
            cur = self.t_next[slot];
        }
        (ret, disc, next_frame)
    }

    /// Samples `batch_size` transitions with the configured sampler and assembles the batch.
    /// Stacks are written straight into the batch tensors' memory (no intermediate copy).
    pub fn sample<R: Rng + ?Sized>(&self, batch_size: usize, rng: &mut R) -> Result<Batch> {
        if self.num_ready == 0 {
            return Err(Error::Replay("no sampleable transitions yet".into()));
        }
        let (b, a) = (batch_size, self.action_dim);
        let per = self.frame_len * self.frame_stack;
        let mut act = vec![0f32; b * a];
        let mut rew = vec![0f32; b];
        let mut dis = vec![0f32; b];
        let mut frames = Vec::with_capacity(b);
        for i in 0..b {
            let seq = self.draw(rng)?;
            let slot = (seq % self.capacity as u64) as usize;
            let (r, d, nf) = self.nstep_of(seq);
            rew[i] = r;
            dis[i] = d;
            act[i * a..(i + 1) * a].copy_from_slice(&self.t_action[slot * a..(slot + 1) * a]);
            frames.push((self.t_obs[slot], nf));
        }
        let (shape, kind) = match self.pixel_frame {
            Some((c, h, w)) => (
                vec![b as i64, (c * self.frame_stack) as i64, h as i64, w as i64],
                Kind::Uint8,
            ),
            None => (vec![b as i64, self.frame_len as i64], Kind::Float),
        };
        let obs = Tensor::empty(shape.as_slice(), (kind, Device::Cpu));
        let next_obs = Tensor::empty(shape.as_slice(), (kind, Device::Cpu));
        // SAFETY: both tensors were just allocated by torch on the CPU, contiguous, with exactly
        // b * per elements of the chosen kind, and nothing else refers to them yet; the slices
        // are dropped before the tensors are returned.
        unsafe {
            if self.pixel_frame.is_some() {
                let o = std::slice::from_raw_parts_mut(obs.data_ptr() as *mut u8, b * per);
                let n = std::slice::from_raw_parts_mut(next_obs.data_ptr() as *mut u8, b * per);
                self.write_stacks(&frames, o, n, |r, f, out| r.write_obs(f, out, &mut []));
            } else {
                let o = std::slice::from_raw_parts_mut(obs.data_ptr() as *mut f32, b * per);
                let n = std::slice::from_raw_parts_mut(next_obs.data_ptr() as *mut f32, b * per);
                self.write_stacks(&frames, o, n, |r, f, out| r.write_obs(f, &mut [], out));
            }
        }
        Ok(Batch {
            obs,
            action: Tensor::from_slice(&act).view([b as i64, a as i64]),
            reward: Tensor::from_slice(&rew).view([b as i64, 1]),
            discount: Tensor::from_slice(&dis).view([b as i64, 1]),
            next_obs,
        })
    }
}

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

/// The per-transition arrays of a replay file, in file order.
struct StoredTransitions {
    frame_prev: Vec<u64>,
    obs: Vec<u64>,
    next_frame: Vec<u64>,
    oldest: Vec<u64>,
    next: Vec<u64>,
    action: Vec<f32>,
    reward: Vec<f32>,
    discount: Vec<f32>,
    flags: Vec<u8>,
    ready: Vec<bool>,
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
            obs,
            next_frame,
            oldest,
            next,
            action,
            reward,
            discount,
            flags,
            ready: ready.iter().map(|&x| x != 0).collect(),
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
            transitions_stored: self.t_obs.len(),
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
            &self.t_obs,
            &self.t_next_frame,
            &self.t_oldest,
            &self.t_next,
        ] {
            u64s(&mut w, v).map_err(io)?;
        }
        for v in [&self.t_action, &self.t_reward, &self.t_discount] {
            f32s(&mut w, v).map_err(io)?;
        }
        w.put(&self.t_flags).map_err(io)?;
        let ready: Vec<u8> = self.t_ready.iter().map(|&r| r as u8).collect();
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
        let num_ready = t.ready.iter().filter(|&&x| x).count();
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
            t_obs: t.obs,
            t_next_frame: t.next_frame,
            t_oldest: t.oldest,
            t_next: t.next,
            t_action: t.action,
            t_reward: t.reward,
            t_discount: t.discount,
            t_flags: t.flags,
            t_ready: t.ready,
            added: h.added,
            num_ready,
            streams: Vec::new(),
        })
    }
}
