//! Frame stacks rebuilt from newest-frame sessions (env.proto, `Observation.pixels`): the server
//! sends one frame per observation, and the learner sees the stacks it would have sent.
use cp3er_proto::{OpenSessionResponse, StepType, Timestep};
use std::collections::HashMap;

/// The current stack of every env of one newest-frame session.
#[derive(Clone, Debug)]
pub struct FrameStacks {
    k: usize,
    frame: usize,
    envs: HashMap<u32, Vec<u8>>,
}

impl FrameStacks {
    /// The stacks of `session`, when its observations carry single frames (it was opened with
    /// `newest_frame_only` by a server that knows the option, and it has pixels).
    pub fn of(session: &OpenSessionResponse) -> Option<FrameStacks> {
        let spec = session
            .observation_specs
            .iter()
            .find(|s| s.name == "pixels")?;
        let size: i64 = spec.shape.iter().product();
        let k = session.frame_stack.max(1) as usize;
        (session.newest_frame_only && size > 0).then(|| FrameStacks {
            k,
            frame: size as usize / k,
            envs: HashMap::new(),
        })
    }

    /// Replaces the pixels of `t`'s observation (and reset observation) by the env's stack.
    pub fn take(&mut self, t: &mut Timestep) -> Result<(), String> {
        let first = t.step_type == StepType::First as i32;
        if let Some(o) = t.observation.as_mut() {
            o.pixels = self.rebuild(t.env_id, std::mem::take(&mut o.pixels), first)?;
        }
        if let Some(o) = t.reset_observation.as_mut() {
            o.pixels = self.rebuild(t.env_id, std::mem::take(&mut o.pixels), true)?;
        }
        Ok(())
    }

    /// The stack after `px`: the whole stack as sent, `k` copies of one frame that starts an
    /// episode, or the old stack with its oldest frame dropped and `px` appended.
    fn rebuild(&mut self, env: u32, px: Vec<u8>, new_episode: bool) -> Result<Vec<u8>, String> {
        let whole = self.k * self.frame;
        let stack = if px.len() == whole {
            px
        } else if px.len() != self.frame {
            return Err(format!(
                "env {env}: pixels of {} bytes, expected {whole} (a stack) or {} (one frame)",
                px.len(),
                self.frame
            ));
        } else if new_episode {
            px.repeat(self.k)
        } else {
            let old = self.envs.get(&env).ok_or_else(|| {
                format!("env {env}: one frame before the env's first observation")
            })?;
            let mut s = Vec::with_capacity(whole);
            s.extend_from_slice(&old[self.frame..]);
            s.extend_from_slice(&px);
            s
        };
        self.envs.insert(env, stack.clone());
        Ok(stack)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cp3er_proto::{Observation, TensorSpec};

    fn session(newest: bool, k: u32) -> OpenSessionResponse {
        OpenSessionResponse {
            frame_stack: k,
            newest_frame_only: newest,
            observation_specs: vec![TensorSpec {
                name: "pixels".into(),
                shape: vec![3 * k as i64, 1, 1],
                ..Default::default()
            }],
            ..Default::default()
        }
    }

    fn ts(step: StepType, px: &[u8], reset: Option<&[u8]>) -> Timestep {
        let obs = |p: &[u8]| Observation {
            pixels: p.to_vec(),
            state: vec![],
        };
        Timestep {
            env_id: 0,
            step_type: step as i32,
            observation: Some(obs(px)),
            reset_observation: reset.map(obs),
            ..Default::default()
        }
    }

    /// Frames of 3 one-pixel channels, frame n = [n, n, n].
    fn f(n: u8) -> Vec<u8> {
        vec![n; 3]
    }

    fn cat(frames: &[u8]) -> Vec<u8> {
        frames.iter().flat_map(|&n| f(n)).collect()
    }

    #[test]
    fn stacks_follow_the_protos_rule() {
        assert!(FrameStacks::of(&session(false, 3)).is_none());
        let mut s = FrameStacks::of(&session(true, 3)).expect("newest-frame session");
        let pixels = |t: &Timestep| t.observation.as_ref().map(|o| o.pixels.clone());
        let mut t = ts(StepType::First, &f(1), None);
        s.take(&mut t).unwrap();
        assert_eq!(pixels(&t), Some(cat(&[1, 1, 1])));
        for (n, want) in [(2, [1, 1, 2]), (3, [1, 2, 3]), (4, [2, 3, 4])] {
            let mut t = ts(StepType::Mid, &f(n), None);
            s.take(&mut t).unwrap();
            assert_eq!(pixels(&t), Some(cat(&want)));
        }
        // a failed step sends its unchanged stack whole; the episode restarts from a reset frame
        let mut t = ts(StepType::Last, &cat(&[2, 3, 4]), Some(&f(9)));
        s.take(&mut t).unwrap();
        assert_eq!(pixels(&t), Some(cat(&[2, 3, 4])));
        let reset = t.reset_observation.as_ref().map(|o| o.pixels.clone());
        assert_eq!(reset, Some(cat(&[9, 9, 9])));
        let mut t = ts(StepType::Mid, &f(5), None);
        s.take(&mut t).unwrap();
        assert_eq!(pixels(&t), Some(cat(&[9, 9, 5])));
        // a normal end: its last frame shifts in, then the new episode's first frame
        let mut t = ts(StepType::Last, &f(6), Some(&f(7)));
        s.take(&mut t).unwrap();
        assert_eq!(pixels(&t), Some(cat(&[9, 5, 6])));
        let mut t = ts(StepType::Mid, &f(8), None);
        s.take(&mut t).unwrap();
        assert_eq!(pixels(&t), Some(cat(&[7, 7, 8])));
    }

    #[test]
    fn bad_lengths_and_frames_before_a_start_are_errors() {
        let mut s = FrameStacks::of(&session(true, 3)).expect("newest-frame session");
        let err = s.take(&mut ts(StepType::Mid, &f(1), None)).unwrap_err();
        assert!(err.contains("before the env's first observation"), "{err}");
        let err = s.take(&mut ts(StepType::First, &[0; 5], None)).unwrap_err();
        assert!(err.contains("pixels of 5 bytes, expected 9"), "{err}");
    }
}
