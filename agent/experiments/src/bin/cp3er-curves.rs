//! `cp3er-curves`: plots metrics of `cp3er train` runs against agent steps, one panel per
//! metric, seeds of a group as mean and min-max band, and prints the final eval returns.
//!
//!   cp3er-curves --group CP3ER=runs/a-s1,runs/a-s2 --group Consistency-AC=runs/b-s1,runs/b-s2 \
//!       --panel eval:episode_return --panel train:dormant_ratio --out fig.png --table
use anyhow::{Context, Result};
use clap::Parser;
use cp3er_experiments::curves::{smooth, table_row, RunGroup};
use cp3er_experiments::figure::{draw_groups, load_font};
use plotters::prelude::*;
use std::path::PathBuf;

#[derive(Parser)]
#[command(about = "Plot metrics.jsonl curves of cp3er train runs, grouped over seeds")]
struct Args {
    /// A group of runs, LABEL=dir1,dir2,... (repeatable; one curve with band per group).
    #[arg(long, required = true)]
    group: Vec<String>,
    /// A panel, KIND:KEY with KIND train or eval (repeatable). Default: eval:episode_return.
    #[arg(long)]
    panel: Vec<String>,
    /// Smooth train-row metrics over this many consecutive rows (episodes).
    #[arg(long, default_value_t = 1)]
    smooth: usize,
    /// Title above the panels.
    #[arg(long, default_value = "")]
    title: String,
    /// Output PNG.
    #[arg(long)]
    out: PathBuf,
    /// Print a Markdown table of the final eval returns (mean ± std over the group's runs).
    #[arg(long)]
    table: bool,
}

fn main() -> Result<()> {
    let a = Args::parse();
    let groups = a
        .group
        .iter()
        .map(|s| RunGroup::parse(s))
        .collect::<Result<Vec<_>>>()?;
    let panels = if a.panel.is_empty() {
        vec!["eval:episode_return".to_string()]
    } else {
        a.panel.clone()
    };
    load_font()?;
    let w = 760 * panels.len() as u32;
    let root = BitMapBackend::new(&a.out, (w, 520)).into_drawing_area();
    root.fill(&WHITE)?;
    let root = if a.title.is_empty() {
        root
    } else {
        root.titled(&a.title, ("sans-serif", 20))?
    };
    let areas = root.split_evenly((1, panels.len()));
    for (area, p) in areas.iter().zip(&panels) {
        let (kind, key) = p
            .split_once(':')
            .with_context(|| format!("{p:?}: expected KIND:KEY"))?;
        let mut gs = Vec::new();
        for g in &groups {
            let mut c = g.curves(kind, key)?;
            if kind == "train" && a.smooth > 1 {
                c.curves = c.curves.iter().map(|s| smooth(s, a.smooth)).collect();
            }
            gs.push(c);
        }
        draw_groups(
            area,
            &gs,
            &format!("{kind} {key}"),
            "agent steps",
            key,
            None,
        )?;
    }
    root.present()
        .with_context(|| format!("writing {}", a.out.display()))?;
    println!("wrote {}", a.out.display());
    if a.table {
        println!("| group | runs | agent steps | final eval return (mean ± std) | per seed |");
        println!("|---|---|---|---|---|");
        for g in &groups {
            println!("{}", table_row(g)?);
        }
    }
    Ok(())
}
