//! The embedded env server: `cp3er train` with no `--servers` starts `cp3er-env-server` on a free
//! loopback port, waits for its health check, and stops it on exit, Ctrl-C, error and crash alike.
use anyhow::{bail, Context, Result};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A `cp3er-env-server` child process on 127.0.0.1.
pub struct LocalServer {
    child: Child,
    /// `127.0.0.1:PORT`.
    pub addr: String,
    _dir: TempDir,
}

/// Finds the server executable: `$CP3ER_ENV_SERVER`, then the repository's `.venv` next to this
/// binary (`target/release/cp3er` -> `.venv/bin/cp3er-env-server`), then `PATH`.
pub fn find_server_command() -> Result<PathBuf> {
    if let Some(p) = std::env::var_os("CP3ER_ENV_SERVER") {
        return Ok(PathBuf::from(p));
    }
    let exe = std::env::current_exe().context("locating the cp3er binary")?;
    for dir in exe.ancestors().skip(1) {
        let candidate = dir.join(".venv/bin/cp3er-env-server");
        if candidate.is_file() {
            return Ok(candidate);
        }
    }
    let path = std::env::var_os("PATH").unwrap_or_default();
    for dir in std::env::split_paths(&path) {
        let candidate = dir.join("cp3er-env-server");
        if candidate.is_file() {
            return Ok(candidate);
        }
    }
    bail!(
        "cannot find cp3er-env-server: run scripts/setup.sh, set CP3ER_ENV_SERVER to its path, \
         or pass --servers host:port of a running server"
    )
}

impl LocalServer {
    /// Starts the server and returns once its gRPC health check answers SERVING.
    pub fn start(extra_args: &[String], startup_timeout: Duration) -> Result<Self> {
        let cmd = find_server_command()?;
        let dir = TempDir::new()?;
        let port_file = dir.0.join("port");
        let log_path = dir.0.join("server.log");
        let log = std::fs::File::create(&log_path)?;
        let mut command = Command::new(&cmd);
        command
            .args(["--listen", "127.0.0.1", "--port", "0", "--port-file"])
            .arg(&port_file)
            .args(extra_args)
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log);
        // SAFETY: only async-signal-safe libc calls between fork and exec.
        unsafe {
            command.pre_exec(|| {
                // Own process group: a terminal's Ctrl-C reaches only us, and we stop the server.
                libc::setpgid(0, 0);
                // If we die, even by SIGKILL, the kernel sends the server SIGTERM.
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                // No signal blocked: the child inherits the mask, and `cp3er` blocks SIGINT and
                // SIGTERM in every thread (agent/core/src/signals.rs), which would leave the
                // server deaf to our SIGTERM.
                let mut none: libc::sigset_t = std::mem::zeroed();
                libc::sigemptyset(&mut none);
                libc::pthread_sigmask(libc::SIG_SETMASK, &none, std::ptr::null_mut());
                Ok(())
            });
        }
        let child = command
            .spawn()
            .with_context(|| format!("starting {}", cmd.display()))?;
        let mut server = LocalServer {
            child,
            addr: String::new(),
            _dir: dir,
        };
        let deadline = Instant::now() + startup_timeout;
        loop {
            if let Ok(text) = std::fs::read_to_string(&port_file) {
                if let Ok(port) = text.trim().parse::<u16>() {
                    server.addr = format!("127.0.0.1:{port}");
                    break;
                }
            }
            if let Some(status) = server.child.try_wait()? {
                bail!(
                    "cp3er-env-server exited with {status} before listening:\n{}",
                    tail(&log_path)
                );
            }
            if Instant::now() > deadline {
                bail!(
                    "cp3er-env-server did not start within {startup_timeout:?}:\n{}",
                    tail(&log_path)
                );
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?;
        rt.block_on(wait_serving(&server.addr, deadline))
            .with_context(|| format!("health check of {}:\n{}", server.addr, tail(&log_path)))?;
        tracing::info!(addr = %server.addr, command = %cmd.display(), "embedded env server is serving");
        Ok(server)
    }
}

/// Polls `grpc.health.v1.Health/Check` until the server says SERVING or the deadline passes.
pub async fn wait_serving(addr: &str, deadline: Instant) -> Result<()> {
    use tonic_health::pb::HealthCheckRequest;
    use tonic_health::pb::{health_check_response::ServingStatus, health_client::HealthClient};
    let mut last = String::from("no answer");
    while Instant::now() < deadline {
        let endpoint = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))?
            .connect_timeout(Duration::from_secs(2))
            .timeout(Duration::from_secs(2));
        match endpoint.connect().await {
            Ok(channel) => {
                let mut client = HealthClient::new(channel);
                match client.check(HealthCheckRequest::default()).await {
                    Ok(r) if r.get_ref().status == ServingStatus::Serving as i32 => return Ok(()),
                    Ok(r) => last = format!("status {}", r.get_ref().status),
                    Err(e) => last = e.to_string(),
                }
            }
            Err(e) => last = e.to_string(),
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    bail!("{addr} is not serving: {last}")
}

impl Drop for LocalServer {
    fn drop(&mut self) {
        let pid = self.child.id() as i32;
        // SIGTERM drains in-flight requests; escalate to SIGKILL if it takes too long.
        unsafe {
            libc::kill(pid, libc::SIGTERM);
        }
        let deadline = Instant::now() + Duration::from_secs(10);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn tail(path: &Path) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(20)..].join("\n")
}

/// A temporary folder removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new() -> Result<Self> {
        let base = std::env::temp_dir().join(format!(
            "cp3er-{}-{}",
            std::process::id(),
            Instant::now().elapsed().as_nanos() ^ rand_suffix()
        ));
        std::fs::create_dir_all(&base)?;
        Ok(TempDir(base))
    }
}

fn rand_suffix() -> u128 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0)
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}
