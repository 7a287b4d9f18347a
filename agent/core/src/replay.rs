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

mod file;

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

/// One env step of a stream, as [`Replay::push`] stores it: the action taken from the stream's
/// current observation, what the env answered, and whether the episode ended there.
#[derive(Clone, Copy, Debug)]
pub struct Transition<'a> {
    /// The policy-space action (`action_dim` values).
    pub action: &'a [f32],
    pub reward: f32,
    /// The env's discount of this step (0 past a terminal is applied by the replay).
    pub discount: f32,
    /// The observation after the step.
    pub next_obs: ObsRef<'a>,
    /// The episode ended at a terminal state: no bootstrap from `next_obs`.
    pub terminated: bool,
    /// The episode was cut off (a time limit): bootstrap from `next_obs`.
    pub truncated: bool,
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
    /// The stored transitions, one slot each (slot = sequence number % capacity).
    t: Columns,
    added: u64,
    num_ready: usize,
    streams: Vec<Option<Stream>>,
}

/// The per-transition arrays, one entry (`action_dim` for `action`) per slot, in the file's
/// order (what [`Replay::save`] writes).
#[derive(Debug, Default)]
struct Columns {
    /// Newest frame of the observation.
    obs: Vec<u64>,
    /// Newest frame of the next observation.
    next_frame: Vec<u64>,
    /// Oldest frame of the observation's stack (the slot is sampleable while it is held).
    oldest: Vec<u64>,
    /// Sequence number of the stream's next transition in the episode (NONE at its end).
    next: Vec<u64>,
    action: Vec<f32>,
    reward: Vec<f32>,
    /// The env's discount, 0 at a terminal.
    discount: Vec<f32>,
    /// TERMINATED, TRUNCATED or 0.
    flags: Vec<u8>,
    /// The n-step window is complete.
    ready: Vec<bool>,
}

impl Columns {
    /// Slots in use.
    fn len(&self) -> usize {
        self.obs.len()
    }

    /// Writes transition `t` into `slot` (at most one past the last slot in use: the arrays grow
    /// together), not ready, with no next transition yet.
    fn set(&mut self, slot: usize, obs: u64, next_frame: u64, oldest: u64, t: &Transition) {
        let a = t.action.len();
        if slot == self.len() {
            self.obs.push(0);
            self.next_frame.push(0);
            self.oldest.push(0);
            self.next.push(NONE);
            self.action.extend(std::iter::repeat_n(0.0, a));
            self.reward.push(0.0);
            self.discount.push(0.0);
            self.flags.push(0);
            self.ready.push(false);
        }
        self.obs[slot] = obs;
        self.next_frame[slot] = next_frame;
        self.oldest[slot] = oldest;
        self.next[slot] = NONE;
        self.action[slot * a..(slot + 1) * a].copy_from_slice(t.action);
        self.reward[slot] = t.reward;
        self.discount[slot] = if t.terminated { 0.0 } else { t.discount };
        self.flags[slot] = if t.terminated {
            TERMINATED
        } else if t.truncated {
            TRUNCATED
        } else {
            0
        };
        self.ready[slot] = false;
    }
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
            t: Columns::default(),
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

    /// Adds transition `t` of `stream` (from the stream's current observation). After
    /// `t.terminated` (no bootstrap) or `t.truncated` (bootstrap from `t.next_obs`) the episode
    /// is over.
    pub fn push(&mut self, stream: usize, t: Transition) -> Result<()> {
        if t.action.len() != self.action_dim {
            return Err(Error::Replay(format!(
                "action of {} values, expected {}",
                t.action.len(),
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
        let next_frame = self.add_frame(t.next_obs, Some(obs_frame))?;
        let seq = self.added;
        let slot = (seq % self.capacity as u64) as usize;
        if slot < self.t.len() && self.t.ready[slot] {
            self.num_ready -= 1;
        }
        self.t.set(slot, obs_frame, next_frame, oldest, &t);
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
        let ended = t.terminated || t.truncated;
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
            self.t.next[(prev % cap) as usize] = seq;
        }
        for p in now_ready {
            if p + cap >= self.added {
                self.t.ready[(p % cap) as usize] = true;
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
            && self.t.ready[slot]
            && self.t.oldest[slot] + self.frame_cap as u64 >= self.frames_added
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
            ret += disc * self.t.reward[slot];
            disc *= self.gamma * self.t.discount[slot];
            next_frame = self.t.next_frame[slot];
            let flags = self.t.flags[slot];
            if flags & TERMINATED != 0 {
                disc = 0.0;
                break;
            }
            if flags & TRUNCATED != 0 || i + 1 == self.nstep || self.t.next[slot] == NONE {
                break;
            }
            cur = self.t.next[slot];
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
            act[i * a..(i + 1) * a].copy_from_slice(&self.t.action[slot * a..(slot + 1) * a]);
            frames.push((self.t.obs[slot], nf));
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
