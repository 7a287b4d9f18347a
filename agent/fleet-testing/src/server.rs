//! Env servers for the tests: the one place that builds a test server's command line.
use cp3er_fleet::LocalServer;
use std::time::Duration;

/// The env server tests' tasks module (`test/...` tasks that fail on purpose).
pub const TEST_TASKS: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../env-server/tests/fixtures/test_tasks.py"
);

/// The command line of a test server: the test tasks (`--tasks-module` [`TEST_TASKS`]) when
/// `test_tasks`, then `extra`.
pub fn server_args(test_tasks: bool, extra: &[&str]) -> Vec<String> {
    let mut args = Vec::new();
    if test_tasks {
        args.extend(["--tasks-module".to_string(), TEST_TASKS.to_string()]);
    }
    args.extend(extra.iter().map(|a| a.to_string()));
    args
}

/// Starts a local env server with `server_args(test_tasks, extra)` (2 minutes to serve).
pub fn start_server(test_tasks: bool, extra: &[&str]) -> LocalServer {
    LocalServer::start(&server_args(test_tasks, extra), Duration::from_secs(120))
        .expect("a local cp3er-env-server")
}
