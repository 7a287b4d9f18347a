//! Packed timesteps (env.proto, `TimestepBatch`): a session opened with `packed_timesteps`
//! answers every Step and Reset with one batch of packed arrays and one pixel buffer; this turns
//! it back into the `Timestep`s an unpacked session sends, so the rest of the agent sees the
//! same values either way.
use cp3er_proto::{Observation, OpenSessionResponse, Timestep, TimestepBatch};
use std::collections::HashMap;

const TERMINATED: u8 = 1;
const TRUNCATED: u8 = 2;
const HAS_RESET: u8 = 4;
const WHOLE_STACK: u8 = 8;

/// What a packed session's batches hold per env: pixel and state sizes.
#[derive(Clone, Debug)]
pub struct Layout {
    /// Bytes of a whole stack and of one frame (0 without pixels).
    stack: usize,
    frame: usize,
    /// Bytes of a reset observation's pixels: one frame in a newest-frame session.
    reset: usize,
    state_dim: usize,
    has_state: bool,
}

impl Layout {
    /// The layout of `session`'s batches, when the server packs them (it echoed
    /// `packed_timesteps`; a server without the option fills `timesteps` instead).
    pub fn of(session: &OpenSessionResponse) -> Option<Layout> {
        if !session.packed_timesteps {
            return None;
        }
        let size = |name: &str| {
            session
                .observation_specs
                .iter()
                .find(|s| s.name == name)
                .map(|s| s.shape.iter().product::<i64>().max(0) as usize)
        };
        let stack = size("pixels").unwrap_or(0);
        let frame = stack / session.frame_stack.max(1) as usize;
        let state = size("state");
        Some(Layout {
            stack,
            frame,
            reset: if session.newest_frame_only {
                frame
            } else {
                stack
            },
            state_dim: state.unwrap_or(0),
            has_state: state.is_some(),
        })
    }

    /// The batch's timesteps, in its order, with the values an unpacked reply would carry; a
    /// batch whose arrays break env.proto's lengths is an error naming the field.
    pub fn unpack(&self, mut b: TimestepBatch) -> Result<Vec<Timestep>, String> {
        self.check_lengths(&b)?;
        let mut reasons = std::mem::take(&mut b.truncation_reasons);
        let mut at = Cursor::default();
        let out = (0..b.env_ids.len())
            .map(|k| self.timestep(&b, k, &mut at, &mut reasons))
            .collect::<Result<Vec<_>, String>>()?;
        if at.px != b.pixels.len() {
            return Err(format!(
                "TimestepBatch.pixels: {} bytes, the observations take {}",
                b.pixels.len(),
                at.px
            ));
        }
        Ok(out)
    }

    /// Checks the lengths of the batch's arrays against its env count and this layout (the
    /// pixels, whose length depends on the flags, are checked while unpacking).
    fn check_lengths(&self, b: &TimestepBatch) -> Result<(), String> {
        let n = b.env_ids.len();
        let per_env = [
            ("step_types", b.step_types.len()),
            ("rewards", b.rewards.len()),
            ("discounts", b.discounts.len()),
            ("flags", b.flags.len()),
            ("episode_steps", b.episode_steps.len()),
        ];
        for (name, len) in per_env {
            if len != n {
                return Err(format!("TimestepBatch.{name}: {len} entries for {n} envs"));
            }
        }
        if self.has_state && b.states.len() != n * self.state_dim {
            return Err(format!(
                "TimestepBatch.states: {} values, expected {n} x {}",
                b.states.len(),
                self.state_dim
            ));
        }
        let m = b.flags.iter().filter(|&&f| f & HAS_RESET != 0).count();
        if b.reset_pixels.len() != m * self.reset {
            return Err(format!(
                "TimestepBatch.reset_pixels: {} bytes for {m} reset observations of {} bytes",
                b.reset_pixels.len(),
                self.reset
            ));
        }
        if self.has_state && b.reset_states.len() != m * self.state_dim {
            return Err(format!(
                "TimestepBatch.reset_states: {} values for {m} reset observations of {}",
                b.reset_states.len(),
                self.state_dim
            ));
        }
        let keys = b.info_keys.len();
        if b.infos.len() != n * keys {
            return Err(format!(
                "TimestepBatch.infos: {} values, expected {n} x {keys}",
                b.infos.len()
            ));
        }
        Ok(())
    }

    /// The timestep of the batch's `k`-th env: its pixels from `at.px` on (a whole stack or
    /// one frame, as its flags say), its reset observation (if any) the next of the reset
    /// arrays, its truncation reason taken from `reasons`.
    fn timestep(
        &self,
        b: &TimestepBatch,
        k: usize,
        at: &mut Cursor,
        reasons: &mut HashMap<u32, String>,
    ) -> Result<Timestep, String> {
        let f = b.flags[k];
        let len = match (self.stack, f & WHOLE_STACK != 0) {
            (0, _) => 0,
            (s, true) => s,
            (_, false) => self.frame,
        };
        let pixels = b
            .pixels
            .get(at.px..at.px + len)
            .ok_or_else(|| {
                format!(
                    "TimestepBatch.pixels: {} bytes end inside env {k}'s observation",
                    b.pixels.len()
                )
            })?
            .to_vec();
        at.px += len;
        let reset_observation = (f & HAS_RESET != 0).then(|| {
            let r = at.reset;
            at.reset += 1;
            Observation {
                pixels: b.reset_pixels[r * self.reset..(r + 1) * self.reset].to_vec(),
                state: self.state(&b.reset_states, r),
            }
        });
        let keys = b.info_keys.len();
        let info = b
            .info_keys
            .iter()
            .zip(&b.infos[k * keys..(k + 1) * keys])
            .filter(|(_, v)| !v.is_nan())
            .map(|(key, &v)| (key.clone(), v))
            .collect();
        let env_id = b.env_ids[k];
        Ok(Timestep {
            env_id,
            step_type: i32::from(b.step_types[k]),
            observation: Some(Observation {
                pixels,
                state: self.state(&b.states, k),
            }),
            reward: b.rewards[k],
            discount: b.discounts[k],
            terminated: f & TERMINATED != 0,
            truncated: f & TRUNCATED != 0,
            info,
            reset_observation,
            episode_step: b.episode_steps[k],
            truncation_reason: reasons.remove(&env_id).unwrap_or_default(),
        })
    }

    /// The `i`-th state of `v` (rows of `state_dim`), empty without states.
    fn state(&self, v: &[f32], i: usize) -> Vec<f32> {
        if self.has_state {
            let d = self.state_dim;
            v[i * d..(i + 1) * d].to_vec()
        } else {
            Vec::new()
        }
    }
}

/// How far `unpack` has read: bytes of `pixels`, and reset observations.
#[derive(Default)]
struct Cursor {
    px: usize,
    reset: usize,
}

#[cfg(test)]
mod tests {
    use super::*;
    use cp3er_proto::TensorSpec;

    fn session(newest: bool) -> OpenSessionResponse {
        let spec = |name: &str, shape: Vec<i64>| TensorSpec {
            name: name.into(),
            shape,
            ..Default::default()
        };
        OpenSessionResponse {
            frame_stack: 2,
            newest_frame_only: newest,
            packed_timesteps: true,
            observation_specs: vec![spec("pixels", vec![6, 1, 1]), spec("state", vec![2])],
            ..Default::default()
        }
    }

    fn batch() -> TimestepBatch {
        TimestepBatch {
            env_ids: vec![1, 0],
            step_types: vec![2, 3],
            rewards: vec![0.5, 1.5],
            discounts: vec![1.0, 0.0],
            flags: vec![0, TERMINATED | HAS_RESET | WHOLE_STACK],
            episode_steps: vec![4, 9],
            pixels: vec![1, 2, 3, 4, 5, 6, 7, 8, 9],
            states: vec![0.1, 0.2, 0.3, 0.4],
            reset_pixels: vec![10, 11, 12],
            reset_states: vec![0.5, 0.6],
            info_keys: vec!["a".into(), "b".into()],
            infos: vec![1.0, f64::NAN, f64::NAN, 2.0],
            truncation_reasons: [(0, "x".to_string())].into(),
        }
    }

    #[test]
    fn a_batch_unpacks_into_the_timesteps() {
        assert!(Layout::of(&OpenSessionResponse::default()).is_none());
        let t = Layout::of(&session(true)).unwrap().unpack(batch()).unwrap();
        assert_eq!((t[0].env_id, t[0].step_type, t[0].episode_step), (1, 2, 4));
        let obs = |t: &Timestep| t.observation.clone().unwrap();
        assert_eq!(obs(&t[0]).pixels, vec![1, 2, 3]);
        assert_eq!(obs(&t[1]).pixels, vec![4, 5, 6, 7, 8, 9]);
        assert_eq!(obs(&t[1]).state, vec![0.3, 0.4]);
        assert!(t[1].terminated && !t[1].truncated && !t[0].terminated);
        assert_eq!(t[1].truncation_reason, "x");
        assert_eq!(t[0].info.get("a"), Some(&1.0));
        assert_eq!(t[0].info.len() + t[1].info.len(), 2);
        let reset = t[1].reset_observation.clone().unwrap();
        assert_eq!(
            (reset.pixels, reset.state),
            (vec![10, 11, 12], vec![0.5, 0.6])
        );
        assert!(t[0].reset_observation.is_none());
    }

    #[test]
    fn bad_lengths_are_errors_naming_the_field() {
        let l = Layout::of(&session(false)).unwrap(); // reset observations are whole stacks
        let err = l.unpack(batch()).unwrap_err();
        assert!(err.contains("reset_pixels"), "{err}");
        let l = Layout::of(&session(true)).unwrap();
        for (field, b) in [
            (
                "rewards",
                TimestepBatch {
                    rewards: vec![1.0],
                    ..batch()
                },
            ),
            (
                "pixels",
                TimestepBatch {
                    pixels: vec![0; 8],
                    ..batch()
                },
            ),
            (
                "pixels",
                TimestepBatch {
                    pixels: vec![0; 12],
                    ..batch()
                },
            ),
            (
                "infos",
                TimestepBatch {
                    infos: vec![],
                    ..batch()
                },
            ),
        ] {
            let err = l.unpack(b).unwrap_err();
            assert!(err.contains(&format!("TimestepBatch.{field}")), "{err}");
        }
    }
}
