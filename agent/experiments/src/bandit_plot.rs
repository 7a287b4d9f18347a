//! The two figures of the bandit (the paper's Figure "toy example"): the action distribution
//! over training for each method, and the returns.
use anyhow::{Context, Result};
use plotters::prelude::*;
use std::path::Path;

use crate::bandit::{reward, BanditConfig, Method, SeedRun};
use crate::figure::{color, draw_groups, load_font, Group};

/// Grid of action histograms: one row per method, one column per checkpoint, pooled over the
/// seeds (each seed contributes its `eval_samples` actions); the green line is the reward
/// function, scaled to the panel.
pub fn actions_figure(cfg: &BanditConfig, runs: &[SeedRun], out: &Path) -> Result<()> {
    load_font()?;
    let methods: Vec<Method> = Method::ALL
        .into_iter()
        .filter(|m| runs.iter().any(|r| r.method == *m))
        .collect();
    let cols = cfg.checkpoints.len();
    let (pw, ph) = (250u32, 190u32);
    let root = BitMapBackend::new(out, (pw * cols as u32 + 20, ph * methods.len() as u32 + 50))
        .into_drawing_area();
    root.fill(&WHITE)?;
    let root = root.titled(
        "Bandit: sampled actions during training (histogram over all seeds; green: reward)",
        ("sans-serif", 20),
    )?;
    let panels = root.split_evenly((methods.len(), cols));
    let bw = 2.0 / cfg.bins as f64;
    for (mi, m) in methods.iter().enumerate() {
        for (ci, &step) in cfg.checkpoints.iter().enumerate() {
            let area = &panels[mi * cols + ci];
            let mut counts = vec![0f64; cfg.bins];
            let mut total = 0.0;
            for r in runs.iter().filter(|r| r.method == *m) {
                if let Some(h) = r
                    .snapshots
                    .iter()
                    .find(|s| s.step == step)
                    .and_then(|s| s.histogram.as_ref())
                {
                    for (c, &v) in counts.iter_mut().zip(h) {
                        *c += v as f64;
                        total += v as f64;
                    }
                }
            }
            let dens: Vec<f64> = counts.iter().map(|c| c / (total.max(1.0) * bw)).collect();
            let ymax = dens.iter().cloned().fold(1.0, f64::max) * 1.08;
            let mut chart = ChartBuilder::on(area)
                .caption(format!("{}, step {step}", m.name()), ("sans-serif", 13))
                .margin(6)
                .x_label_area_size(22)
                .y_label_area_size(30)
                .build_cartesian_2d(-1.0..1.0, 0.0..ymax)?;
            chart
                .configure_mesh()
                .disable_mesh()
                .x_labels(5)
                .y_labels(3)
                .label_style(("sans-serif", 10))
                .draw()?;
            let c = color(mi);
            chart.draw_series(dens.iter().enumerate().map(|(i, &d)| {
                let x0 = -1.0 + i as f64 * bw;
                Rectangle::new([(x0, 0.0), (x0 + bw, d)], c.mix(0.75).filled())
            }))?;
            chart.draw_series(LineSeries::new(
                (0..=400).map(|i| {
                    let a = -1.0 + i as f64 / 200.0;
                    (a, reward(a) * ymax * 0.92)
                }),
                GREEN.stroke_width(1),
            ))?;
        }
    }
    root.present()
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}

/// Expected return (mean reward of sampled actions) against training steps: mean and min-max
/// over seeds per method.
pub fn returns_figure(runs: &[SeedRun], out: &Path) -> Result<()> {
    load_font()?;
    let groups: Vec<Group> = Method::ALL
        .into_iter()
        .filter(|m| runs.iter().any(|r| r.method == *m))
        .map(|m| Group {
            label: m.name().into(),
            curves: runs
                .iter()
                .filter(|r| r.method == m)
                .map(|r| {
                    r.snapshots
                        .iter()
                        .map(|s| (s.step as f64, s.expected_return))
                        .collect()
                })
                .collect(),
        })
        .filter(|g| !g.curves.is_empty())
        .collect();
    let root = BitMapBackend::new(out, (900, 560)).into_drawing_area();
    root.fill(&WHITE)?;
    draw_groups(
        &root,
        &groups,
        "Bandit: return of the policy (optimum 1.0, broad peak 0.5)",
        "training steps (one episode and one update each)",
        "mean reward of sampled actions",
        Some((0.0, 1.05)),
    )?;
    root.present()
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}
