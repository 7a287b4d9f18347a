//! Curves of `cp3er train` runs (their `metrics.jsonl`): any metric of the train or eval rows
//! against agent steps, grouped (one group = the seeds of one setting), and the final eval
//! returns as mean ± std.
use anyhow::{Context, Result};
use serde_json::Value;
use std::path::{Path, PathBuf};

use crate::bandit::mean_std;
use crate::figure::Group;

/// The rows of a run's metrics.jsonl (unparseable lines, e.g. a torn last line, are skipped).
pub fn read_rows(run: &Path) -> Result<Vec<Value>> {
    let p = run.join("metrics.jsonl");
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    Ok(text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect())
}

/// (agent step, value) of `key` in the rows of `kind` ("train" or "eval").
pub fn series(rows: &[Value], kind: &str, key: &str) -> Vec<(f64, f64)> {
    rows.iter()
        .filter(|r| r.get("kind").and_then(Value::as_str) == Some(kind))
        .filter_map(|r| Some((r.get("step")?.as_f64()?, r.get(key)?.as_f64()?)))
        .collect()
}

/// One setting: a label and the run folders of its seeds.
#[derive(Clone, Debug)]
pub struct RunGroup {
    pub label: String,
    pub runs: Vec<PathBuf>,
}

impl RunGroup {
    /// Parses `LABEL=dir1,dir2,...`.
    pub fn parse(s: &str) -> Result<RunGroup> {
        let (label, dirs) = s
            .split_once('=')
            .with_context(|| format!("{s:?}: expected LABEL=dir1,dir2"))?;
        Ok(RunGroup {
            label: label.into(),
            runs: dirs
                .split(',')
                .filter(|d| !d.is_empty())
                .map(PathBuf::from)
                .collect(),
        })
    }

    /// The group's curves of `key` in `kind` rows, one per run.
    pub fn curves(&self, kind: &str, key: &str) -> Result<Group> {
        let mut curves = Vec::new();
        for r in &self.runs {
            curves.push(series(&read_rows(r)?, kind, key));
        }
        Ok(Group {
            label: self.label.clone(),
            curves,
        })
    }
}

/// A train-row metric smoothed over `w` consecutive rows (the dormant ratio is noisy), so the
/// seeds' points stay aligned by row.
pub fn smooth(points: &[(f64, f64)], w: usize) -> Vec<(f64, f64)> {
    let w = w.max(1);
    points
        .iter()
        .enumerate()
        .map(|(i, &(x, _))| {
            let lo = i.saturating_sub(w - 1);
            let ys = &points[lo..=i];
            (x, ys.iter().map(|p| p.1).sum::<f64>() / ys.len() as f64)
        })
        .collect()
}

/// Final eval return of each run of a group: the last eval row's mean episode return, with the
/// agent step it was measured at.
pub fn final_returns(g: &RunGroup) -> Result<Vec<(f64, f64)>> {
    let mut out = Vec::new();
    for r in &g.runs {
        let s = series(&read_rows(r)?, "eval", "episode_return");
        if let Some(&last) = s.last() {
            out.push(last);
        }
    }
    Ok(out)
}

/// One Markdown table row: label, runs, step of the final eval, mean ± std, per-seed values.
pub fn table_row(g: &RunGroup) -> Result<String> {
    let f = final_returns(g)?;
    let ys: Vec<f64> = f.iter().map(|p| p.1).collect();
    let (m, s) = mean_std(&ys);
    let steps = f.iter().map(|p| p.0).fold(0.0, f64::max);
    let per: Vec<String> = ys.iter().map(|y| format!("{y:.1}")).collect();
    Ok(format!(
        "| {} | {} | {} | {:.1} ± {:.1} | {} |",
        g.label,
        ys.len(),
        steps,
        m,
        s,
        per.join(", ")
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smoothing_keeps_the_x_values() {
        let p = [(1.0, 0.0), (2.0, 2.0), (3.0, 4.0)];
        assert_eq!(smooth(&p, 2), vec![(1.0, 0.0), (2.0, 1.0), (3.0, 3.0)]);
    }

    #[test]
    fn series_reads_one_kind() {
        let rows: Vec<Value> = vec![
            serde_json::json!({"kind": "train", "step": 10, "dormant_ratio": 0.1}),
            serde_json::json!({"kind": "eval", "step": 10, "episode_return": 5.0}),
            serde_json::json!({"kind": "train", "step": 20}),
        ];
        assert_eq!(series(&rows, "train", "dormant_ratio"), vec![(10.0, 0.1)]);
        assert_eq!(series(&rows, "eval", "episode_return"), vec![(10.0, 5.0)]);
    }
}
