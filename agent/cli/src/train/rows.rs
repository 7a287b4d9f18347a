//! Train rows of metrics.jsonl: the per-update figures between two rows ([`Window`]), and the
//! two kinds of train row, both starting with [`head`]: one within long episodes (every 30 s,
//! and at the end of the run) and one at every episode's end.
use super::learner::{Counters, Finished};
use cp3er_agent::UpdateMetrics;
use serde_json::{json, Map, Value};

/// Per-episode and per-update figures between two train rows.
#[derive(Default)]
pub(crate) struct Window {
    pub updates: u64,
    sums: std::collections::BTreeMap<&'static str, f64>,
    /// Seconds of updates (not of storing and acting between them).
    pub update_s: f64,
    /// Seconds the store phase waited for the envs.
    pub env_wait_s: f64,
    dormant: Option<f64>,
    /// Action components the algorithm chose (not uniform exploration), and how many of them
    /// were at a bound of the box (|a| >= 0.999): a saturated policy (the consistency
    /// policy's clamp passes no gradient there) shows here.
    acted: u64,
    at_bound: u64,
    /// Per action component: the sum and the sum of squares of the algorithm's actions, for
    /// `action_std` (a policy collapsed onto one action for every state shows a std near 0).
    act_sum: Vec<f64>,
    act_sq: Vec<f64>,
}

impl Window {
    /// Records the algorithm's actions `a` (rows of `dims` components).
    pub fn add_actions(&mut self, a: &[f32], dims: usize) {
        self.acted += a.len() as u64;
        self.at_bound += a.iter().filter(|x| x.abs() >= 0.999).count() as u64;
        if self.act_sum.len() != dims {
            self.act_sum = vec![0.0; dims];
            self.act_sq = vec![0.0; dims];
        }
        for row in a.chunks_exact(dims) {
            for (j, &x) in row.iter().enumerate() {
                self.act_sum[j] += f64::from(x);
                self.act_sq[j] += f64::from(x) * f64::from(x);
            }
        }
    }

    /// The standard deviation of each action component over the window's actions (all envs and
    /// states), averaged over components; None before the policy acts.
    fn action_std(&self) -> Option<f64> {
        let dims = self.act_sum.len();
        let n = self.acted as f64 / dims.max(1) as f64;
        if dims == 0 || n < 1.0 {
            return None;
        }
        let var = |j: usize| (self.act_sq[j] / n - (self.act_sum[j] / n).powi(2)).max(0.0);
        Some((0..dims).map(|j| var(j).sqrt()).sum::<f64>() / dims as f64)
    }

    pub fn add(&mut self, m: &UpdateMetrics) {
        self.updates += 1;
        let scalars = [
            ("critic_loss", m.critic_loss),
            ("mean_q", m.mean_q),
            ("actor_q", m.actor_q),
            ("consistency_loss", m.consistency_loss),
            ("actor_loss", m.actor_loss),
            ("critic_std", m.critic_std),
        ];
        for (k, v) in scalars {
            if v.is_finite() {
                *self.sums.entry(k).or_default() += v;
            }
        }
        if let Some(d) = m.dormant_ratio {
            self.dormant = Some(d);
        }
    }
    /// The window's columns of a train row.
    pub fn row(&self) -> Map<String, Value> {
        let mut out = Map::new();
        for (k, v) in &self.sums {
            out.insert((*k).into(), json!(v / self.updates.max(1) as f64));
        }
        out.insert("updates_in_row".into(), json!(self.updates));
        out.insert("update_s".into(), json!(self.update_s));
        out.insert("env_wait_s".into(), json!(self.env_wait_s));
        if self.acted > 0 {
            out.insert(
                "action_at_bound".into(),
                json!(self.at_bound as f64 / self.acted as f64),
            );
        }
        if let Some(std) = self.action_std() {
            out.insert("action_std".into(), json!(std));
        }
        if let Some(d) = self.dormant {
            out.insert("dormant_ratio".into(), json!(d));
        }
        out
    }
}

/// The start of every train row: the window's figures, the kind and the counters' frame and
/// step.
fn head(window: &Window, c: &Counters) -> Map<String, Value> {
    let mut row = window.row();
    row.insert("kind".into(), json!("train"));
    row.insert("frame".into(), json!(c.frame));
    row.insert("step".into(), json!(c.step));
    row
}

/// A train row of the updates since the last row, at the run's wall time `wall` and `fps`
/// frames per second since that row.
pub(crate) fn window_row(window: &Window, c: &Counters, wall: f64, fps: f64) -> Value {
    let mut row = head(window, c);
    row.insert("wall_time".into(), json!(wall));
    row.insert("fps".into(), json!(fps));
    row.insert("skipped_updates".into(), json!(c.skipped_updates));
    Value::Object(row)
}

/// The train row of an episode's end: its return and success, and the updates since the last
/// row.
pub(crate) fn episode_row(f: &Finished) -> Value {
    let (c, e) = (&f.c, &f.episode);
    let mut row = head(&f.window, c);
    row.insert("episode".into(), json!(c.episodes));
    row.insert("wall_time".into(), json!(e.wall));
    row.insert("fps".into(), json!(c.frame as f64 / e.wall.max(1e-9)));
    row.insert("episode_return".into(), json!(e.ret));
    row.insert("success".into(), json!(e.success));
    row.insert("skipped_updates".into(), json!(c.skipped_updates));
    Value::Object(row)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_action_std_and_bounds_match_their_formulas() {
        let mut w = Window::default();
        assert!(w.action_std().is_none() && !w.row().contains_key("action_std"));
        // Component 0: 1, -1, 1, -1 (std 1, all at a bound); component 1: 0.5 always (std 0).
        w.add_actions(&[1.0, 0.5, -1.0, 0.5], 2);
        w.add_actions(&[1.0, 0.5, -1.0, 0.5], 2);
        assert!((w.action_std().unwrap() - 0.5).abs() < 1e-9);
        let row = w.row();
        assert_eq!(row["action_at_bound"], json!(0.5));
        // A policy collapsed onto one corner for every state: std 0, every component at a bound.
        let mut c = Window::default();
        c.add_actions(&[1.0, -1.0, 1.0, -1.0, 1.0, -1.0], 2);
        assert!(c.action_std().unwrap().abs() < 1e-9);
        assert_eq!(c.row()["action_at_bound"], json!(1.0));
        // Three values 0, 0.3, 0.6 in one component: population std 0.3 * sqrt(2/3).
        let mut t = Window::default();
        t.add_actions(&[0.0, 0.3, 0.6], 1);
        assert!((t.action_std().unwrap() - 0.3 * (2.0f64 / 3.0).sqrt()).abs() < 1e-6);
    }
}
