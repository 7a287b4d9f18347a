//! A short version of the bandit run of docs/results.md (3 seeds, 500 training steps instead of
//! 5 seeds and 1500), asserting the ordering the full run shows: Consistency-AC collapses to a
//! single action in every seed and ends below both regularized consistency policies on average;
//! the Gaussian MaxEnt policy ends on the broad peak. (The full run does NOT show the paper's
//! "the regularized policy finds the narrow peak in most seeds"; see docs/results.md.)
use cp3er_experiments::bandit::{self, BanditConfig, Method};

#[test]
fn short_bandit_run_shows_the_full_runs_ordering() {
    tch::set_num_threads(1);
    let full = BanditConfig::full();
    let cfg = BanditConfig {
        train_steps: 500,
        eval_every: 50,
        checkpoints: vec![0, 500],
        ..full
    };
    let seeds = 0..3u64;
    let mut runs = Vec::new();
    for m in Method::ALL {
        for s in seeds.clone() {
            runs.push(bandit::train(&cfg, m, s).expect("bandit run"));
        }
    }
    let sum = |m| bandit::summarize(&runs, m);
    let (gp, cac, mcp, cp3er) = (
        sum(Method::MaxEntGp),
        sum(Method::ConsistencyAc),
        sum(Method::MaxEntCp),
        sum(Method::Cp3er),
    );
    eprintln!(
        "{}",
        bandit::table(&[gp.clone(), cac.clone(), mcp.clone(), cp3er.clone()])
    );
    for r in runs.iter().filter(|r| r.method == Method::ConsistencyAc) {
        assert!(
            r.last().action_std < 0.02,
            "Consistency-AC seed {} did not collapse: action std {}",
            r.seed,
            r.last().action_std
        );
    }
    assert!(
        cac.final_return_mean < mcp.final_return_mean,
        "Consistency-AC {} >= MaxEnt CP {}",
        cac.final_return_mean,
        mcp.final_return_mean
    );
    assert!(
        cac.final_return_mean < cp3er.final_return_mean,
        "Consistency-AC {} >= CP3ER {}",
        cac.final_return_mean,
        cp3er.final_return_mean
    );
    assert_eq!(
        gp.on_broad, gp.seeds,
        "MaxEnt GP off the broad peak: {gp:?}"
    );
}
