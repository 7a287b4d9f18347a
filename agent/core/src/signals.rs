//! SIGINT and SIGTERM taken by one thread of their own, never by a thread that computes.
//!
//! oneDNN 3.10 (libtorch 2.11's) points the stack register into the heap while its JIT float32
//! GEMM kernels run (uxlfoundation/oneDNN#4845, fixed in 3.11.2). A signal handler that runs on
//! such a thread writes its frame into the heap, and glibc aborts later ("corrupted size vs.
//! prev_size while consolidating"): a `cp3er train` stopped by SIGINT died so about once in 20
//! stops once its products ran on oneDNN (agent/core/src/matmul.rs). So no handler is installed.
//! [`route_stop_signals`] blocks both signals in the calling thread, which every thread started
//! after it inherits, and one thread takes them with `sigwait`. Until [`stop_flag`] is asked
//! for, a stop signal ends the process as it would by default; after, it sets the flag. Process-
//! wide, so binaries call it, first thing in `main`; the library never does.
use std::io;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::OnceLock;

/// The signals that stop a run.
pub const STOP_SIGNALS: [libc::c_int; 2] = [libc::SIGINT, libc::SIGTERM];

static STOP: AtomicBool = AtomicBool::new(false);
static GRACEFUL: AtomicBool = AtomicBool::new(false);
static ROUTED: OnceLock<()> = OnceLock::new();

fn stop_set() -> libc::sigset_t {
    // SAFETY: sigemptyset initialises the set; sigaddset adds valid signal numbers to it.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        for s in STOP_SIGNALS {
            libc::sigaddset(&mut set, s);
        }
        set
    }
}

/// Blocks SIGINT and SIGTERM in this thread (and so in every thread it starts from now on) and
/// starts the thread that takes them. Call it before any other thread exists: a thread started
/// earlier keeps the old mask and may still run a signal's default action. Idempotent.
pub fn route_stop_signals() -> io::Result<()> {
    if ROUTED.get().is_some() {
        return Ok(());
    }
    let set = stop_set();
    // SAFETY: `set` is an initialised signal set; the old mask is not asked for.
    let rc = unsafe { libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()) };
    if rc != 0 {
        return Err(io::Error::from_raw_os_error(rc));
    }
    std::thread::Builder::new()
        .name("stop-signals".into())
        .spawn(move || take_signals(set))?;
    let _ = ROUTED.set(());
    Ok(())
}

/// The signal thread's loop: each stop signal sets the flag once a caller asked for it, or ends
/// the process by the signal's default action.
fn take_signals(set: libc::sigset_t) {
    loop {
        let mut sig: libc::c_int = 0;
        // SAFETY: `set` is initialised and `sig` is a valid place for the signal number.
        if unsafe { libc::sigwait(&set, &mut sig) } != 0 {
            continue;
        }
        if GRACEFUL.load(Ordering::SeqCst) {
            STOP.store(true, Ordering::SeqCst);
        } else {
            default_action(sig);
        }
    }
}

/// Ends the process as `sig`'s default action does (its exit status says which signal).
fn default_action(sig: libc::c_int) {
    // SAFETY: restores the default disposition, unblocks `sig` in this thread only, and sends
    // it to this thread, whose default action ends the whole process.
    unsafe {
        libc::signal(sig, libc::SIG_DFL);
        let mut one: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut one);
        libc::sigaddset(&mut one, sig);
        libc::pthread_sigmask(libc::SIG_UNBLOCK, &one, std::ptr::null_mut());
        libc::raise(sig);
    }
    std::process::exit(128 + sig);
}

/// From now on a stop signal sets the returned flag instead of ending the process (a training
/// loop checks it, checkpoints and returns). Routes the signals first if the binary did not,
/// which is safe only where no other thread exists yet.
pub fn stop_flag() -> io::Result<&'static AtomicBool> {
    route_stop_signals()?;
    GRACEFUL.store(true, Ordering::SeqCst);
    Ok(&STOP)
}

/// Makes `cmd`'s child start with no signal blocked: a child inherits the signal mask, and with
/// the stop signals blocked here a server or encoder would not stop on SIGTERM.
pub fn unblocked_in_child(cmd: &mut std::process::Command) -> &mut std::process::Command {
    use std::os::unix::process::CommandExt;
    // SAFETY: only async-signal-safe calls (sigemptyset, pthread_sigmask) between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            let mut none: libc::sigset_t = std::mem::zeroed();
            libc::sigemptyset(&mut none);
            libc::pthread_sigmask(libc::SIG_SETMASK, &none, std::ptr::null_mut());
            Ok(())
        })
    }
}
