//! Env servers for the tests: the one place that builds a test server's command line.
use cp3er_fleet::LocalServer;
use std::time::Duration;

/// The command line of a test server: the test tasks (`test/...`, see the server's
/// `testtasks.py`) when `test_tasks`, then `extra`.
pub fn server_args(test_tasks: bool, extra: &[&str]) -> Vec<String> {
    let mut args = Vec::new();
    if test_tasks {
        args.push("--test-tasks".to_string());
    }
    args.extend(extra.iter().map(|a| a.to_string()));
    args
}

/// Starts a local env server with `server_args(test_tasks, extra)` (2 minutes to serve).
pub fn start_server(test_tasks: bool, extra: &[&str]) -> LocalServer {
    LocalServer::start(&server_args(test_tasks, extra), Duration::from_secs(120))
        .expect("a local cp3er-env-server")
}
