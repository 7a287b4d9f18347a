//! Stepping over `StepStream`: the stream path rebuilds whole stacks, and queued steps are
//! pipelined through a slow link.
use cp3er_fleet::proto::{ObservationKind, RenderQuality, Timestep};
use cp3er_fleet::{ClientOptions, Event, Fleet, FleetOptions, SessionOptions, StepRpc};
use cp3er_fleet_testing::proxy::DelayProxy;
use cp3er_fleet_testing::server::start_server;
use cp3er_fleet_testing::{
    client_options, ready, session_options, stepped, test_runtime, wait_for,
};
use std::time::{Duration, Instant};

/// The fleet's stream path rebuilds the stacks too: a newest-frame pixel session (packed)
/// stepped over `StepStream` gives the learner, byte for byte, what a whole-stack session stepped
/// over unary `Step` gives (same seeds and actions, across an autoreset).
#[test]
fn the_stream_path_gives_whole_stacks_of_newest_frame_sessions() {
    let server = start_server(false, &[]);
    let o = |newest| SessionOptions {
        task: "dmc/cartpole_balance".into(),
        num_envs: 2,
        seed: 3,
        frame_stack: 3,
        action_repeat: 16, // 63-step episodes
        image_size: 16,
        observations: ObservationKind::Pixels,
        newest_frame_only: newest,
        packed_timesteps: newest,
        render_quality: RenderQuality::Fast, // cheap frames: the test compares two sessions of one quality
    };
    let start = |newest, rpc| {
        let copts = ClientOptions {
            step_rpc: rpc,
            ..client_options(Duration::from_secs(60))
        };
        Fleet::start(&server.addr, o(newest), copts, FleetOptions::default()).unwrap()
    };
    let mut fleets = [start(true, StepRpc::Stream), start(false, StepRpc::Unary)];
    let pix = |t: &Timestep| t.observation.as_ref().map(|o| o.pixels.clone());
    let rpix = |t: &Timestep| t.reset_observation.as_ref().map(|o| o.pixels.clone());
    let mut firsts = Vec::new();
    for f in fleets.iter_mut() {
        match wait_for(f, 60, "Ready", ready(0)).0 {
            Event::Ready { session, first, .. } => {
                firsts.push(first.iter().map(pix).collect::<Vec<_>>());
                assert_eq!(session.newest_frame_only, firsts.len() == 1);
                assert_eq!(session.packed_timesteps, firsts.len() == 1);
            }
            e => panic!("{e:?}"),
        }
    }
    assert_eq!(firsts[0], firsts[1]);
    let mut ends = 0;
    for i in 0..65 {
        let a = vec![(i as f32 * 0.37).sin(), (i as f32 * 0.71).cos()];
        let mut got = Vec::new();
        for f in fleets.iter_mut() {
            f.step(0, a.clone());
            match wait_for(f, 30, "Stepped", stepped(0)).0 {
                Event::Stepped { timesteps, .. } => got.push(timesteps),
                e => panic!("{e:?}"),
            }
        }
        for (x, y) in got[0].iter().zip(&got[1]) {
            assert_eq!(pix(x), pix(y), "step {i} env {}", x.env_id);
            assert_eq!(pix(x).map(|p| p.len()), Some(9 * 16 * 16));
            assert_eq!(rpix(x), rpix(y));
            ends += usize::from(x.reset_observation.is_some());
        }
    }
    assert_eq!(ends, 2);
    for f in fleets {
        f.close();
    }
}

/// Queues `n` steps on server 0 at once; the seconds until all their replies are in.
fn time_queued_steps(fleet: &mut Fleet, n: usize) -> f64 {
    let t = Instant::now();
    for _ in 0..n {
        fleet.step(0, vec![0.0; 2]);
    }
    for i in 0..n {
        wait_for(fleet, 30, &format!("Stepped {i} of {n}"), stepped(0));
    }
    t.elapsed().as_secs_f64()
}

#[test]
fn steps_are_pipelined_on_the_stream_through_a_slow_link() {
    // A link with 250 ms latency from the server: one reply in flight at a time (unary
    // Step) pays it on every step; StepStream writes every queued request at once.
    let server = start_server(false, &[]);
    let proxy_rt = test_runtime();
    let delay = Duration::from_millis(250);
    let proxy = DelayProxy::start(&proxy_rt, server.addr.clone(), delay);
    let n = 8;
    let mut took = Vec::new();
    for rpc in [StepRpc::Stream, StepRpc::Unary] {
        let copts = ClientOptions {
            step_rpc: rpc,
            ..client_options(Duration::from_secs(20))
        };
        let mut fleet = Fleet::start(
            &proxy.addr,
            session_options(),
            copts,
            FleetOptions::default(),
        )
        .unwrap();
        wait_for(&mut fleet, 60, "Ready", ready(0));
        // The stream opens with its first request: time steps on an open stream.
        time_queued_steps(&mut fleet, 1);
        took.push(time_queued_steps(&mut fleet, n));
        fleet.close();
    }
    let d = delay.as_secs_f64();
    // The same steps one at a time: the link's latency each (the test can tell).
    assert!(
        took[1] > (n as f64 - 1.0) * d,
        "unary took {:.2} s",
        took[1]
    );
    // Pipelined, they pay it about once (a ratio, not a wall-time bound: a loaded machine
    // slows the server's steps in both runs alike; with steps of 100 ms each the ratio is
    // still 2.7).
    assert!(
        took[1] > 2.0 * took[0],
        "{n} queued steps over StepStream took {:.2} s, one at a time over Step {:.2} s: \
         not pipelined",
        took[0],
        took[1]
    );
}
