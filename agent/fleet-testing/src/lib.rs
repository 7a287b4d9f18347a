//! Test support for the fleet and the `cp3er` binary (a dev-dependency, never in the product):
//! real env servers (`server`), TCP proxies (`proxy`), a relay server (`relay`), and the
//! options and event waits of a two-env state session.

pub mod proxy;
pub mod relay;
pub mod server;

use cp3er_fleet::proto::{ObservationKind, RenderQuality};
use cp3er_fleet::{ClientOptions, Connection, Event, Fleet, SessionOptions};
use std::time::{Duration, Instant};

/// Two envs of cartpole_swingup from states: what most tests open.
pub fn session_options() -> SessionOptions {
    SessionOptions {
        task: "dmc/cartpole_swingup".into(),
        num_envs: 2,
        seed: 7,
        frame_stack: 1,
        action_repeat: 2,
        image_size: 84,
        observations: ObservationKind::State,
        newest_frame_only: true,
        packed_timesteps: true,
        render_quality: RenderQuality::Suite,
    }
}

/// The one-thread runtime the tests' proxies and relays run on.
pub fn test_runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap()
}

/// Short backoffs and open deadlines, and `call_timeout`.
pub fn client_options(call_timeout: Duration) -> ClientOptions {
    ClientOptions {
        call_timeout,
        open_timeout: Duration::from_secs(60),
        max_backoff: Duration::from_millis(500),
        ..ClientOptions::default()
    }
}

/// Events until one matches `want` (returned with those before it); panics after `secs`.
pub fn wait_for(
    fleet: &mut Fleet,
    secs: u64,
    what: &str,
    want: impl Fn(&Event) -> bool,
) -> (Event, Vec<Event>) {
    let deadline = Instant::now() + Duration::from_secs(secs);
    let mut before = Vec::new();
    while Instant::now() < deadline {
        if let Some(e) = fleet.next_event(Duration::from_millis(200)) {
            if want(&e) {
                return (e, before);
            }
            before.push(e);
        }
    }
    panic!("no {what} within {secs} s; events: {before:?}");
}

/// Matches `Ready` of `server`.
pub fn ready(server: usize) -> impl Fn(&Event) -> bool {
    move |e| matches!(e, Event::Ready { server: s, .. } if *s == server)
}

/// Matches a two-env `Stepped` of `server`.
pub fn stepped(server: usize) -> impl Fn(&Event) -> bool {
    move |e| matches!(e, Event::Stepped { server: s, timesteps } if *s == server && timesteps.len() == 2)
}

/// Opens (and closes) a session on `addr` directly: Ok only if the server has room for it.
pub fn open_direct(addr: &str) -> Result<(), String> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut c = Connection::connect(addr, &client_options(Duration::from_secs(20)))
            .await
            .map_err(|e| e.message)?;
        let s = c
            .open(&session_options(), 1)
            .await
            .map_err(|s| format!("{:?}: {}", s.code(), s.message()))?;
        c.close(&s.session_id).await.map_err(|s| s.to_string())
    })
}
