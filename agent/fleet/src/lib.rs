//! The Rust client of a farm of cp3er env servers (`cp3er-env-server`, speaking
//! `proto/cp3er/env/v1/env.proto`): a learner drives many servers, each holding one session of
//! K envs, without knowing which are up.
//!
//! - [`Fleet`] opens a session on every server of a list and steps them on command; each
//!   server's replies and failures come back as [`Event`]s. A server that fails is reported
//!   `Down` and reconnected with backoff (a new session, a new seed); a host name that resolves
//!   to several addresses (a Kubernetes headless service) is one server per address, followed
//!   as the addresses change.
//! - [`Connection`] is one server's session calls (open, reset, step, close), for a caller that
//!   wants no fleet (an evaluation). Newest-frame and packed sessions come back as whole-stack
//!   `Timestep`s either way ([`frames`], [`packed`]).
//! - [`LocalServer`] starts a `cp3er-env-server` on a loopback port and stops it on drop.
//!
//! Options are plain values ([`SessionOptions`], [`ClientOptions`], [`FleetOptions`]); the
//! token and the TLS CA are passed in, never read from the environment.
//!
//! # Example
//!
//! A fleet of two servers, each stepped as soon as it has answered:
//!
//! ```no_run
//! use cp3er_fleet::proto::{ObservationKind, RenderQuality};
//! use cp3er_fleet::{ClientOptions, Event, Fleet, FleetOptions, SessionOptions};
//! use std::time::Duration;
//!
//! let session = SessionOptions {
//!     task: "dmc/cartpole_swingup".into(),
//!     num_envs: 4,
//!     seed: 1,
//!     frame_stack: 1,
//!     action_repeat: 2,
//!     image_size: 84,
//!     observations: ObservationKind::State,
//!     newest_frame_only: true,
//!     packed_timesteps: true,
//!     render_quality: RenderQuality::Suite,
//! };
//! let client = ClientOptions {
//!     token: Some("the farm's token".into()),
//!     ..ClientOptions::default()
//! };
//! let servers = "10.0.0.5:50051,envs.farm.svc:50051";
//! let mut fleet = Fleet::start(servers, session, client, FleetOptions::default())?;
//! let mut action_dim = 0;
//! for _ in 0..1000 {
//!     match fleet.next_event(Duration::from_secs(60)) {
//!         Some(Event::Ready { server, session, .. }) => {
//!             let spec = cp3er_fleet::continuous_action_spec(&session)?;
//!             action_dim = spec.shape.iter().product::<i64>() as usize;
//!             fleet.step(server, vec![0.0; 4 * action_dim]);
//!         }
//!         Some(Event::Stepped { server, timesteps }) => {
//!             let reward: f32 = timesteps.iter().map(|t| t.reward).sum();
//!             println!("server {server}: reward {reward}");
//!             fleet.step(server, vec![0.0; 4 * action_dim]);
//!         }
//!         Some(Event::Down { server, error, .. }) => eprintln!("server {server} down: {error}"),
//!         Some(_) => {}
//!         None => break,
//!     }
//! }
//! fleet.close();
//! # Ok::<(), anyhow::Error>(())
//! ```
//!
//! A server that is not there is reported down, and retried:
//!
//! ```
//! # use cp3er_fleet::proto::{ObservationKind, RenderQuality};
//! # use cp3er_fleet::{ClientOptions, Event, Fleet, FleetOptions, SessionOptions};
//! # use std::time::Duration;
//! # let session = SessionOptions {
//! #     task: "dmc/cartpole_swingup".into(), num_envs: 1, seed: 1, frame_stack: 1,
//! #     action_repeat: 2, image_size: 84, observations: ObservationKind::State,
//! #     newest_frame_only: true, packed_timesteps: true, render_quality: RenderQuality::Suite,
//! # };
//! let mut fleet = Fleet::start(
//!     "127.0.0.1:1",
//!     session,
//!     ClientOptions::default(),
//!     FleetOptions::default(),
//! )?;
//! match fleet.next_event(Duration::from_secs(30)) {
//!     Some(Event::Down { server: 0, fatal: false, .. }) => {}
//!     other => panic!("expected a down server, got {other:?}"),
//! }
//! fleet.close();
//! # Ok::<(), anyhow::Error>(())
//! ```
#![warn(missing_docs)]

mod action;
pub mod addresses;
mod connection;
mod driver;
mod fleet;
pub mod frames;
pub mod local;
mod messages;
mod options;
pub mod packed;
pub mod seed;
mod server_task;
mod stream;
mod supervisor;

pub use action::continuous_action_spec;
pub use addresses::{parse_servers, resolve_servers, system_resolver, Resolver, ServerEntry};
pub use connection::{CallError, Connection};
pub use cp3er_proto as proto;
pub use fleet::Fleet;
pub use local::LocalServer;
pub use messages::Event;
pub use options::{ClientOptions, FleetOptions, SessionOptions, StepRpc};
pub use stream::StepStream;
