//! `cp3er plot`: learning curves from runs' metrics.jsonl; runs with the same task and preset are
//! one curve (mean over seeds, shaded min-max spread).
use crate::rundir::read_metrics;
use anyhow::{bail, Context, Result};
use plotters::prelude::*;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Fonts tried for axis labels (Debian's fonts-dejavu-core, installed by scripts/setup.sh).
const FONTS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
];

/// One run's eval curve: (frame, value) points.
pub struct Curve {
    pub label: String,
    pub points: Vec<(f64, f64)>,
}

/// Reads a run's eval rows: `episode_return` (or `success_rate`) against `frame`.
pub fn eval_curve(run: &Path, success: bool) -> Result<Curve> {
    let key = if success {
        "success_rate"
    } else {
        "episode_return"
    };
    curve(run, "eval", key)
}

/// The curve of `key` in a run's rows of `kind` against `frame`, labelled by task,
/// observations, algorithm (with its proxy when not PPE) and preset.
pub fn curve(run: &Path, kind: &str, key: &str) -> Result<Curve> {
    let rows = read_metrics(run)?;
    let points: Vec<(f64, f64)> = rows
        .iter()
        .filter(|r| r.get("kind").and_then(Value::as_str) == Some(kind))
        .filter_map(|r| {
            let v = r.get(key)?;
            let y = v
                .as_f64()
                .or_else(|| v.as_bool().map(|b| f64::from(u8::from(b))))?;
            Some((r.get("frame")?.as_f64()?, y))
        })
        .collect();
    let info = std::fs::read_to_string(run.join("run.json")).ok();
    let task = info
        .as_deref()
        .and_then(|t| serde_json::from_str::<Value>(t).ok())
        .and_then(|v| {
            Some(format!(
                "{} ({})",
                v.get("task")?.as_str()?,
                v.get("obs")?.as_str()?
            ))
        })
        .unwrap_or_else(|| run.display().to_string());
    let method = crate::run_config::RunConfig::from_file(&run.join("config.toml"))
        .map(|r| r.agent)
        .map(|c| {
            let algo = match (c.algo, c.method.proxy) {
                (cp3er_agent::Algo::Cp3er, cp3er_agent::Proxy::Ppe) => "cp3er".to_string(),
                (cp3er_agent::Algo::Cp3er, p) => format!("cp3er proxy={p:?}"),
                (a, _) => a.key().to_string(),
            };
            format!("{algo} {}", c.name)
        })
        .unwrap_or_default();
    Ok(Curve {
        label: format!("{task} {method}").trim().to_string(),
        points,
    })
}

/// An axis label for a frame count: 0, 2500, 40k, 1.5M.
fn frames_label(x: f64) -> String {
    let a = x.abs();
    let short = |v: f64, unit: &str| {
        let t = format!("{v:.1}");
        format!("{}{unit}", t.strip_suffix(".0").unwrap_or(&t))
    };
    if a >= 1e6 {
        short(x / 1e6, "M")
    } else if a >= 1e4 {
        short(x / 1e3, "k")
    } else {
        format!("{x:.0}")
    }
}

/// Mean and min-max over curves of one group, at the frames of the first curve.
fn aggregate(curves: &[&Curve]) -> Vec<(f64, f64, f64, f64)> {
    let Some(first) = curves.first() else {
        return vec![];
    };
    first
        .points
        .iter()
        .filter_map(|&(x, _)| {
            let ys: Vec<f64> = curves
                .iter()
                .filter_map(|c| c.points.iter().find(|p| p.0 == x).map(|p| p.1))
                .collect();
            if ys.len() < curves.len() {
                return None;
            }
            let mean = ys.iter().sum::<f64>() / ys.len() as f64;
            let lo = ys.iter().cloned().fold(f64::INFINITY, f64::min);
            let hi = ys.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            Some((x, mean, lo, hi))
        })
        .collect()
}

fn load_font() -> Result<()> {
    for f in FONTS {
        if let Ok(bytes) = std::fs::read(f) {
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                return Ok(());
            }
        }
    }
    bail!("no font for the plot labels: install fonts-dejavu-core (scripts/setup.sh does)")
}

/// Draws the groups of curves into a PNG.
pub fn draw(curves: &[Curve], out: &Path, ylabel: &str) -> Result<()> {
    load_font()?;
    let mut groups: BTreeMap<&str, Vec<&Curve>> = BTreeMap::new();
    for c in curves.iter().filter(|c| !c.points.is_empty()) {
        groups.entry(c.label.as_str()).or_default().push(c);
    }
    if groups.is_empty() {
        bail!("no eval rows in the given runs yet");
    }
    let all = curves.iter().flat_map(|c| c.points.iter());
    let (mut x1, mut y0, mut y1) = (1.0f64, f64::INFINITY, f64::NEG_INFINITY);
    for &(x, y) in all {
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if y1 - y0 < 1e-9 {
        y1 = y0 + 1.0;
    }
    let root = BitMapBackend::new(out, (900, 560)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .margin(16)
        .x_label_area_size(44)
        .y_label_area_size(64)
        .build_cartesian_2d(
            0.0..x1 * 1.02,
            (y0 - 0.05 * (y1 - y0))..(y1 + 0.05 * (y1 - y0)),
        )?;
    let y_digits = if y1 - y0 >= 10.0 { 0 } else { 2 };
    chart
        .configure_mesh()
        .x_desc("environment frames")
        .y_desc(ylabel)
        .x_label_formatter(&|x| frames_label(*x))
        .y_label_formatter(&|y| format!("{y:.y_digits$}"))
        .label_style(("sans-serif", 15))
        .draw()?;
    for (i, (label, group)) in groups.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        let agg = aggregate(group);
        if group.len() > 1 {
            let mut band: Vec<(f64, f64)> = agg.iter().map(|p| (p.0, p.3)).collect();
            band.extend(agg.iter().rev().map(|p| (p.0, p.2)));
            chart.draw_series(std::iter::once(Polygon::new(band, color.mix(0.2).filled())))?;
        }
        let name = format!("{label} (n={})", group.len());
        chart
            .draw_series(LineSeries::new(
                agg.iter().map(|p| (p.0, p.1)),
                color.stroke_width(2),
            ))?
            .label(name)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .position(SeriesLabelPosition::LowerRight)
        .draw()?;
    root.present()
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}

/// Config fields that set a run's length or logging, not its method, or that the label names
/// already (algorithm, preset): never appended to a label.
const NOT_METHOD: [&str; 7] = [
    "algo",
    "name",
    "num_train_frames",
    "eval_every_frames",
    "eval_episodes",
    "checkpoint_every_frames",
    "dormant_every",
];

/// For each run, `key=value` for every config field (but [`NOT_METHOD`]) whose value is not the
/// same in all of `configs` (a run without a readable config counts as differing in none), so
/// runs that differ in, e.g., `critic_init_scale` are drawn as separate curves.
fn distinguishing(configs: &[Option<toml::Table>]) -> Vec<String> {
    let known: Vec<&toml::Table> = configs.iter().flatten().collect();
    let mut keys: Vec<&String> = known.iter().flat_map(|t| t.keys()).collect();
    keys.sort();
    keys.dedup();
    let differ: Vec<&String> = keys
        .into_iter()
        .filter(|k| !NOT_METHOD.contains(&k.as_str()))
        .filter(|k| known.iter().any(|t| t.get(*k) != known[0].get(*k)))
        .collect();
    configs
        .iter()
        .map(|c| match c {
            Some(t) => differ
                .iter()
                .filter_map(|k| Some(format!("{k}={}", t.get(*k)?)))
                .collect::<Vec<_>>()
                .join(" "),
            None => String::new(),
        })
        .collect()
}

/// Appends to each curve's label the config fields that tell its run from the others.
fn label_differences(curves: &mut [Curve], runs: &[PathBuf]) {
    let configs: Vec<Option<toml::Table>> = runs
        .iter()
        .map(|r| {
            let text = std::fs::read_to_string(r.join("config.toml")).ok()?;
            toml::from_str(&text).ok()
        })
        .collect();
    for (c, extra) in curves.iter_mut().zip(distinguishing(&configs)) {
        if !extra.is_empty() {
            c.label = format!("{} {extra}", c.label);
        }
    }
}

pub fn run_cmd(a: &crate::PlotArgs) -> Result<()> {
    let curves = a
        .runs
        .iter()
        .map(|r: &PathBuf| eval_curve(r, a.success))
        .collect::<Result<Vec<_>>>()?;
    let mut ylabel = if a.success {
        "eval success rate"
    } else {
        "eval episode return"
    };
    let curves = if curves.iter().all(|c| c.points.is_empty()) {
        // Before the first evaluation: the training episodes' returns are there already.
        let key = if a.success {
            "success"
        } else {
            "episode_return"
        };
        let train = a
            .runs
            .iter()
            .map(|r: &PathBuf| curve(r, "train", key))
            .collect::<Result<Vec<_>>>()?;
        if train.iter().all(|c| c.points.is_empty()) {
            bail!("no eval or train episode rows in the given runs yet");
        }
        eprintln!("no evaluation in these runs yet: plotting the training episodes' returns");
        ylabel = if a.success {
            "train episode success"
        } else {
            "train episode return"
        };
        train
    } else {
        curves
    };
    let mut curves = curves;
    label_differences(&mut curves, &a.runs);
    draw(&curves, &a.out, ylabel)?;
    println!("wrote {}", a.out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_labels_are_short() {
        let l: Vec<String> = [0.0, 2500.0, 10000.0, 45000.0, 102000.0, 1.5e6, 3e6]
            .into_iter()
            .map(frames_label)
            .collect();
        assert_eq!(l, ["0", "2500", "10k", "45k", "102k", "1.5M", "3M"]);
    }

    #[test]
    fn mean_and_spread_over_seeds() {
        let a = Curve {
            label: "t".into(),
            points: vec![(0.0, 1.0), (10.0, 3.0)],
        };
        let b = Curve {
            label: "t".into(),
            points: vec![(0.0, 3.0), (10.0, 7.0)],
        };
        let agg = aggregate(&[&a, &b]);
        assert_eq!(agg, vec![(0.0, 2.0, 1.0, 3.0), (10.0, 5.0, 3.0, 7.0)]);
    }

    #[test]
    fn labels_name_the_fields_that_tell_runs_apart() {
        let t = |s: &str| Some(toml::from_str::<toml::Table>(s).unwrap());
        let configs = [
            t("lr = 0.0003\ncritic_init_scale = 0.001\nnum_train_frames = 20000"),
            t("lr = 0.0003\ncritic_init_scale = 0.1\nnum_train_frames = 30000"),
            t("lr = 0.0003\ncritic_init_scale = 0.1\nnum_train_frames = 20000"),
            None,
        ];
        // lr is the same everywhere and the budget is not the method: only the scale is named.
        assert_eq!(
            distinguishing(&configs),
            vec![
                "critic_init_scale=0.001".to_string(),
                "critic_init_scale=0.1".into(),
                "critic_init_scale=0.1".into(),
                String::new(),
            ]
        );
        // Runs of one config: no suffix at all.
        assert_eq!(
            distinguishing(&configs[1..3]),
            vec![String::new(), String::new()]
        );
    }
}
