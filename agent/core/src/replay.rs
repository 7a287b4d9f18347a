//! Replay for many interleaved environment streams, with n-step returns exact across episode
//! ends and prioritized proximal experience (PPE, eq. 8) or uniform sampling.
//!
//! Each frame is stored once: a transition keeps the sequence number of the newest frame of its
//! observation, each frame links to the previous frame of its episode, and stacks are rebuilt at
//! sample time (the server's rule: at a reset the first frame repeated, then one frame shifted in
//! per step, oldest first). Memory per transition is about one frame plus scalars.
use rand::Rng;
use std::collections::VecDeque;
use tch::{Kind, Tensor};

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
    pub fn sample<R: Rng + ?Sized>(&self, batch_size: usize, rng: &mut R) -> Result<Batch> {
        if self.num_ready == 0 {
            return Err(Error::Replay("no sampleable transitions yet".into()));
        }
        let b = batch_size;
        let a = self.action_dim;
        let per = self.frame_len * self.frame_stack;
        let is_px = self.pixel_frame.is_some();
        let (mut opx, mut npx) = if is_px {
            (vec![0u8; b * per], vec![0u8; b * per])
        } else {
            (vec![], vec![])
        };
        let (mut ost, mut nst) = if is_px {
            (vec![], vec![])
        } else {
            (vec![0f32; b * per], vec![0f32; b * per])
        };
        let mut act = vec![0f32; b * a];
        let mut rew = vec![0f32; b];
        let mut dis = vec![0f32; b];
        for i in 0..b {
            let seq = self.draw(rng)?;
            let slot = (seq % self.capacity as u64) as usize;
            let (r, d, nf) = self.nstep_of(seq);
            rew[i] = r;
            dis[i] = d;
            act[i * a..(i + 1) * a].copy_from_slice(&self.t_action[slot * a..(slot + 1) * a]);
            let range = i * per..(i + 1) * per;
            if is_px {
                self.write_obs(self.t_obs[slot], &mut opx[range.clone()], &mut []);
                self.write_obs(nf, &mut npx[range], &mut []);
            } else {
                self.write_obs(self.t_obs[slot], &mut [], &mut ost[range.clone()]);
                self.write_obs(nf, &mut [], &mut nst[range]);
            }
        }
        let (obs, next_obs) = match self.pixel_frame {
            Some((c, h, w)) => {
                let shape = [b as i64, (c * self.frame_stack) as i64, h as i64, w as i64];
                (
                    Tensor::from_data_size(&opx, &shape, Kind::Uint8),
                    Tensor::from_data_size(&npx, &shape, Kind::Uint8),
                )
            }
            None => {
                let shape = [b as i64, self.frame_len as i64];
                (
                    Tensor::from_slice(&ost).view(shape),
                    Tensor::from_slice(&nst).view(shape),
                )
            }
        };
        Ok(Batch {
            obs,
            action: Tensor::from_slice(&act).view([b as i64, a as i64]),
            reward: Tensor::from_slice(&rew).view([b as i64, 1]),
            discount: Tensor::from_slice(&dis).view([b as i64, 1]),
            next_obs,
        })
    }
}
