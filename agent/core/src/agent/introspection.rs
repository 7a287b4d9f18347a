//! Hooks into the agent's update for the reference tests (tests/reference.rs: the losses without
//! a step, the gradients an update stepped with) and the update benchmark (examples/bench.rs:
//! per-phase times, host syncs, the encoder's memory layout). Built only with the
//! `introspection` feature, which the crate's own tests and examples turn on: not part of the
//! API.
use tch::{Device, Kind, Tensor};

use super::{Agent, UpdateNoise};
use crate::replay::Batch;

/// The losses of one update at the current weights (for reference checks).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Losses {
    pub critic: f64,
    pub mean_q: f64,
    pub actor_q: f64,
    pub consistency: f64,
    pub actor: f64,
}

impl Agent {
    /// The losses of an update on `batch` with `noise`, at the current weights, without a step.
    pub fn losses(&self, batch: &Batch, noise: &UpdateNoise) -> Losses {
        tch::no_grad(|| {
            let inp = self.inputs(batch, noise);
            let (obs, next_obs) = self.augment(&inp);
            let (h, next_h) = self.encode(&obs, &next_obs);
            let y = self.critic_targets(&inp, &next_h);
            let (cl, mq, _) = self.critic_objective(&inp, &h, &y);
            let (al, aq, lc, _) = self.actor_objective(&inp, &h);
            let v = Vec::<f64>::try_from(
                Tensor::stack(&[cl, mq, aq, lc, al], 0)
                    .to_kind(Kind::Double)
                    .to_device(Device::Cpu),
            )
            .unwrap_or_default();
            Losses {
                critic: v[0],
                mean_q: v[1],
                actor_q: v[2],
                consistency: v[3],
                actor: v[4],
            }
        })
    }

    /// Device-to-host reads done by the updates so far: one per update (its metrics, skip flags
    /// and dormant ratio, read together). Each is a host sync on a GPU; host-to-device copies are
    /// non-blocking from pinned memory there.
    pub fn host_syncs(&self) -> u64 {
        self.hooks.host_syncs
    }

    /// Turns the per-phase timing of updates on or off (on CUDA, timing waits for the device at
    /// the end of every phase, which adds syncs: leave it off outside benchmarks).
    pub fn set_profiling(&mut self, on: bool) {
        self.hooks.profiling = on;
    }

    /// Seconds per phase of the last update when profiling was on: `upload`, `augment`,
    /// `encoder`, `encoder_next`, `critic_target`, `critic_forward`, `critic_backward`, `critic_step`,
    /// `actor_forward`, `actor_backward`, `actor_step`, `target_update`, `readback`.
    pub fn phase_times(&self) -> &[(&'static str, f64)] {
        &self.hooks.phases
    }

    /// Keeps the gradients of every update for [`Agent::last_gradients`] (for reference checks).
    pub fn set_recording_gradients(&mut self, on: bool) {
        self.hooks.recording = on;
        self.hooks.grads.clear();
    }

    /// The gradients the last update stepped with, when recording: the critic loss's (eq. 9)
    /// for `encoder.*` and `critic.*`, then the actor loss's (eq. 6, after the critic step) for
    /// `actor.*`, named as in [`Agent::named_weights`]; an undefined gradient (a variable the
    /// loss does not reach) comes back as zeros.
    pub fn last_gradients(&self) -> &[(String, Tensor)] {
        &self.hooks.grads
    }

    /// Uses channels-last (NHWC) tensors in the encoder's convolutions (the same values; only
    /// the memory layout and so the speed change).
    pub fn set_channels_last(&mut self, on: bool) {
        if let Some(e) = self.encoder.as_mut() {
            e.channels_last = on;
        }
    }
}
