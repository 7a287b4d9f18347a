//! The experiments of issue 6 that fit on a CPU: the 1D continuous bandit of section 6.1
//! ([`bandit`]) and curve plots of `cp3er train` runs ([`curves`]). [`figure`] holds the shared
//! plotting helpers.
pub mod bandit;
pub mod bandit_plot;
pub mod curves;
pub mod figure;
pub mod gaussian;
