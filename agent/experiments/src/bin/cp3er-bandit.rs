//! `cp3er-bandit`: the 1D continuous bandit of section 6.1. Trains MaxEnt GP (SAC),
//! Consistency-AC, MaxEnt CP and CP3ER on the same budget for several seeds, prints the result
//! table, and writes the two figures and the raw results.
//!
//!   cp3er-bandit --seeds 5 --out docs/figures
use anyhow::Result;
use clap::Parser;
use cp3er_experiments::bandit::{self, BanditConfig, Method};
use cp3er_experiments::bandit_plot::{actions_figure, returns_figure};
use std::path::PathBuf;

#[derive(Parser)]
#[command(about = "The 1D continuous bandit of CP3ER's section 6.1")]
struct Args {
    /// Seeds per method (0, 1, ..., n-1).
    #[arg(long, default_value_t = 5)]
    seeds: u64,
    /// Training steps after the warm-up (one episode and one update each).
    #[arg(long)]
    steps: Option<usize>,
    /// Folder for bandit_actions.png, bandit_returns.png and bandit_results.json.
    #[arg(long, default_value = "docs/figures")]
    out: PathBuf,
    /// Weight eta of the consistency loss for MaxEnt CP and CP3ER (the paper's 0.05).
    #[arg(long, default_value_t = 0.05)]
    eta: f64,
    /// Methods to train (comma-separated names: gp, cac, maxent-cp, cp3er); all by default.
    #[arg(long, value_delimiter = ',', value_parser = clap::builder::PossibleValuesParser::new(Method::ALL.map(Method::key)))]
    methods: Vec<String>,
    /// Torch intra-op threads.
    #[arg(long, default_value_t = 1)]
    threads: i32,
}

fn main() -> Result<()> {
    let a = Args::parse();
    tch::set_num_threads(a.threads);
    let mut cfg = BanditConfig::full();
    if let Some(s) = a.steps {
        let scale = s as f64 / cfg.train_steps as f64;
        cfg.checkpoints = cfg
            .checkpoints
            .iter()
            .map(|&c| (c as f64 * scale).round() as usize)
            .collect();
        cfg.eval_every = (cfg.eval_every as f64 * scale).round().max(1.0) as usize;
        cfg.train_steps = s;
    }
    anyhow::ensure!(
        a.eta.is_finite() && a.eta > 0.0,
        "--eta must be a finite number > 0 (got {}); Consistency-AC is the method with eta = 0",
        a.eta
    );
    cfg.eta = a.eta;
    let methods: Vec<Method> = Method::ALL
        .into_iter()
        .filter(|m| a.methods.is_empty() || a.methods.iter().any(|n| n == m.key()))
        .collect();
    std::fs::create_dir_all(&a.out)?;
    let mut runs = Vec::new();
    for &m in &methods {
        for seed in 0..a.seeds {
            let r = bandit::train(&cfg, m, seed)?;
            let l = r.last();
            eprintln!(
                "{:<16} seed {seed}: return {:.3}, on narrow {:.2}, on broad {:.2}, std {:.3} ({:.0} s)",
                m.name(),
                l.expected_return,
                l.frac_narrow,
                l.frac_broad,
                l.action_std,
                r.wall_s
            );
            runs.push(r);
        }
    }
    let summaries: Vec<_> = methods
        .iter()
        .map(|&m| bandit::summarize(&runs, m))
        .collect();
    println!("{}", bandit::table(&summaries));
    actions_figure(&cfg, &runs, &a.out.join("bandit_actions.png"))?;
    returns_figure(&runs, &a.out.join("bandit_returns.png"))?;
    let json = serde_json::json!({ "config": cfg, "summaries": summaries, "runs": runs });
    std::fs::write(
        a.out.join("bandit_results.json"),
        serde_json::to_string(&json)?,
    )?;
    println!(
        "wrote {}/bandit_actions.png, bandit_returns.png, bandit_results.json",
        a.out.display()
    );
    Ok(())
}
