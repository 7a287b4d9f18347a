//! Failover: stalled, draining, ended and refused streams, reconnections that close what the
//! lost connection left, and server names whose addresses change.
use cp3er_fleet::{Event, Fleet, FleetOptions, Resolver};
use cp3er_fleet_testing::proxy::FreezeProxy;
use cp3er_fleet_testing::relay::start_relay;
use cp3er_fleet_testing::server::start_server;
use cp3er_fleet_testing::{
    client_options, open_direct, ready, session_options, stepped, test_runtime, wait_for,
};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[test]
fn a_name_whose_addresses_change_moves_the_fleet_to_the_new_servers() {
    // Two real servers, each with room for one session only: a session the fleet leaves
    // open would block the direct opens below.
    let a = start_server(false, &["--max-sessions", "1"]);
    let b = start_server(false, &["--max-sessions", "1"]);
    let answer = Arc::new(Mutex::new(vec![a.addr.clone()]));
    let asked = Arc::new(Mutex::new(Vec::<String>::new()));
    let (ans, log) = (answer.clone(), asked.clone());
    let resolver: Resolver = Arc::new(move |hp: &str| {
        log.lock().unwrap().push(hp.to_string());
        Ok(ans.lock().unwrap().clone())
    });
    let mut fleet = Fleet::start_with_resolver(
        "envs.farm.test:50051",
        session_options(),
        client_options(Duration::from_secs(20)),
        FleetOptions {
            refresh: Duration::from_millis(300),
            epoch: 0,
        },
        resolver,
    )
    .unwrap();
    assert_eq!(fleet.initial_addrs(), vec![a.addr.clone()]);
    assert_eq!(fleet.addr(1), None);
    wait_for(&mut fleet, 60, "Ready of server 0", ready(0));
    fleet.step(0, vec![0.0; 2]);
    wait_for(&mut fleet, 30, "Stepped of server 0", stepped(0));
    assert!(asked
        .lock()
        .unwrap()
        .iter()
        .all(|h| h == "envs.farm.test:50051"));

    // The pod behind the name is replaced: a new address, the old one gone.
    *answer.lock().unwrap() = vec![b.addr.clone()];
    let (_, before) = wait_for(&mut fleet, 60, "Ready of server 1", ready(1));
    let added = before
        .iter()
        .position(|e| matches!(e, Event::Added { server: 1, addr } if *addr == b.addr));
    assert!(added.is_some(), "no Added before Ready: {before:?}");
    let removed = |e: &Event| matches!(e, Event::Removed { server: 0, addr } if *addr == a.addr);
    if !before.iter().any(removed) {
        wait_for(&mut fleet, 30, "Removed of server 0", removed);
    }
    assert_eq!(fleet.addr(0), Some(a.addr.clone()));
    assert_eq!(fleet.addr(1), Some(b.addr.clone()));
    // Training goes on on the new server; the removed one takes no more steps.
    fleet.step(1, vec![0.5; 2]);
    fleet.step(0, vec![0.5; 2]);
    let (_, before) = wait_for(&mut fleet, 30, "Stepped of server 1", stepped(1));
    assert!(
        before
            .iter()
            .all(|e| !matches!(e, Event::Stepped { server: 0, .. })),
        "{before:?}"
    );
    // The fleet closed its session on the removed server: there is room for one again.
    open_direct(&a.addr).expect("the removed server's session was left open");
    // Both addresses now: the old one comes back as a new server (indices are not reused).
    *answer.lock().unwrap() = vec![a.addr.clone(), b.addr.clone()];
    let (_, before) = wait_for(&mut fleet, 60, "Ready of server 2", ready(2));
    assert!(
        before
            .iter()
            .any(|e| matches!(e, Event::Added { server: 2, addr } if *addr == a.addr)),
        "{before:?}"
    );
    fleet.step(2, vec![0.0; 2]);
    wait_for(&mut fleet, 30, "Stepped of server 2", stepped(2));
    // A failed or empty resolution keeps the servers.
    *answer.lock().unwrap() = vec![];
    std::thread::sleep(Duration::from_millis(1500));
    while let Some(e) = fleet.next_event(Duration::from_millis(100)) {
        assert!(!matches!(e, Event::Removed { .. }), "{e:?}");
    }
    fleet.close();
    // Closing the fleet closed its sessions.
    open_direct(&a.addr).expect("server a keeps a session after close");
    open_direct(&b.addr).expect("server b keeps a session after close");
}

#[test]
fn a_stalled_stream_is_a_down_server_within_the_call_timeout() {
    let server = start_server(false, &[]);
    let proxy_rt = test_runtime();
    let proxy = FreezeProxy::start(&proxy_rt, server.addr.clone());
    let call_timeout = Duration::from_secs(2);
    let mut fleet = Fleet::start(
        &proxy.addr,
        session_options(),
        client_options(call_timeout),
        FleetOptions::default(),
    )
    .unwrap();
    wait_for(&mut fleet, 60, "Ready", ready(0));
    fleet.step(0, vec![0.0; 2]);
    wait_for(&mut fleet, 30, "Stepped", stepped(0));
    // The stream is open and idle: no deadline runs while nothing is in flight.
    std::thread::sleep(call_timeout + Duration::from_millis(500));
    fleet.step(0, vec![0.0; 2]);
    wait_for(&mut fleet, 30, "Stepped after an idle spell", stepped(0));
    // Now the link stalls (nothing is closed): the step in flight must end as Down.
    proxy.freeze();
    let t = Instant::now();
    fleet.step(0, vec![0.0; 2]);
    let (down, before) = wait_for(&mut fleet, 30, "Down", |e| {
        matches!(e, Event::Down { server: 0, .. })
    });
    let waited = t.elapsed();
    assert!(
        before.iter().all(|e| !matches!(e, Event::Stepped { .. })),
        "{before:?}"
    );
    assert!(
        matches!(&down, Event::Down { fatal: false, error, .. }
            if error.contains("StepStream: Timeout")),
        "{down:?}"
    );
    // At the call timeout (the slack is for a loaded machine; the default timeout is 60 s).
    assert!(
        waited >= call_timeout && waited < call_timeout + Duration::from_secs(4),
        "Down after {waited:?} with a call timeout of {call_timeout:?}"
    );
    // It reconnects over a new connection and steps again.
    wait_for(&mut fleet, 30, "Ready after the reconnect", ready(0));
    fleet.step(0, vec![0.0; 2]);
    wait_for(&mut fleet, 30, "Stepped after the reconnect", stepped(0));
    fleet.close();
}

#[test]
fn a_draining_server_is_down_at_once_with_no_step_in_flight() {
    // The stream stays open while the learner does not step (evaluation, checkpoints): a
    // server draining on SIGTERM ends it, and that alone is a down server (were an idle
    // stream's end accepted, the next step would go out on a new stream to the dead address,
    // and only the stall timer, 60 s by default, would see it).
    let server = start_server(false, &["--drain-seconds", "1"]);
    let call_timeout = Duration::from_secs(60);
    let mut fleet = Fleet::start(
        &server.addr,
        session_options(),
        client_options(call_timeout),
        FleetOptions::default(),
    )
    .unwrap();
    wait_for(&mut fleet, 60, "Ready", ready(0));
    fleet.step(0, vec![0.0; 2]);
    wait_for(&mut fleet, 30, "Stepped", stepped(0));
    let t = Instant::now();
    // SIGTERM, then wait for the exit (at most 10 s, then SIGKILL), off this thread.
    let stopper = std::thread::spawn(move || drop(server));
    let (down, before) = wait_for(&mut fleet, 30, "Down", |e| {
        matches!(e, Event::Down { server: 0, .. })
    });
    assert!(
        t.elapsed() < call_timeout,
        "Down after {:?}: the stall timer, not the stream's end",
        t.elapsed()
    );
    assert!(
        before.iter().all(|e| !matches!(e, Event::Stepped { .. })),
        "{before:?}"
    );
    assert!(
        matches!(&down, Event::Down { fatal: false, error, .. } if error.contains("StepStream")),
        "{down:?}"
    );
    stopper.join().unwrap();
    // The server is gone: no Ready comes back, and a step sent now is dropped quietly.
    fleet.step(0, vec![0.0; 2]);
    let deadline = Instant::now() + Duration::from_secs(3);
    while Instant::now() < deadline {
        if let Some(e) = fleet.next_event(Duration::from_millis(200)) {
            assert!(
                !matches!(e, Event::Ready { .. } | Event::Stepped { .. }),
                "{e:?} from a stopped server"
            );
        }
    }
    fleet.close();
}

#[test]
fn a_stream_the_server_ends_while_idle_is_a_down_server() {
    // A stream ended with status OK and no step in flight: Down at once, and the session is
    // reopened (accepting the end would step the dead server on a new stream, with only the
    // stall timer, 60 s by default, to catch it).
    use std::sync::atomic::Ordering;
    let server = start_server(false, &[]);
    let rt = test_runtime();
    let (addr, relay) = start_relay(&rt, &server.addr, false);
    let call_timeout = Duration::from_secs(60);
    let mut fleet = Fleet::start(
        &addr,
        session_options(),
        client_options(call_timeout),
        FleetOptions::default(),
    )
    .unwrap();
    wait_for(&mut fleet, 60, "Ready", ready(0));
    for i in 0..2 {
        fleet.step(0, vec![0.0; 2]);
        wait_for(&mut fleet, 30, &format!("Stepped {i}"), stepped(0));
    }
    assert_eq!(relay.streams.load(Ordering::SeqCst), 1);
    // (The relay counts unary Steps only: these went over the stream.)
    assert_eq!(
        relay.steps.load(Ordering::SeqCst),
        0,
        "not stepped on the stream"
    );
    let t = Instant::now();
    relay.end.notify_one();
    let (down, before) = wait_for(&mut fleet, 20, "Down", |e| {
        matches!(e, Event::Down { server: 0, .. })
    });
    assert!(t.elapsed() < call_timeout, "Down after {:?}", t.elapsed());
    assert!(
        matches!(&down, Event::Down { fatal: false, error, .. }
            if error.contains("StepStream ended by the server") && error.contains("0 steps")),
        "{down:?}; before: {before:?}"
    );
    // The server answers again: a new session, stepped on a new stream.
    wait_for(&mut fleet, 60, "Ready after the reconnect", ready(0));
    fleet.step(0, vec![0.0; 2]);
    wait_for(&mut fleet, 30, "Stepped after the reconnect", stepped(0));
    assert_eq!(relay.streams.load(Ordering::SeqCst), 2);
    fleet.close();
}

#[test]
fn a_server_that_refuses_the_stream_is_stepped_with_unary_step() {
    use std::sync::atomic::Ordering;
    let server = start_server(false, &[]);
    let rt = test_runtime();
    let (addr, relay) = start_relay(&rt, &server.addr, true);
    let (streams, steps) = (relay.streams.clone(), relay.steps.clone());
    let mut fleet = Fleet::start(
        &addr,
        session_options(),
        client_options(Duration::from_secs(20)),
        FleetOptions::default(),
    )
    .unwrap();
    wait_for(&mut fleet, 60, "Ready", ready(0));
    // Two steps queued at once (the stream opens with the session, so the refusal may be
    // known already, or come with them): both go over Step, in order.
    fleet.step(0, vec![0.0; 2]);
    fleet.step(0, vec![0.0; 2]);
    for i in 0..2 {
        wait_for(&mut fleet, 30, &format!("Stepped {i}"), stepped(0));
    }
    for i in 2..5 {
        fleet.step(0, vec![0.0; 2]);
        let (_, before) = wait_for(&mut fleet, 30, &format!("Stepped {i}"), stepped(0));
        assert!(
            before.iter().all(|e| !matches!(e, Event::Down { .. })),
            "{before:?}"
        );
    }
    fleet.close();
    // The stream was tried once, then every step went over Step.
    assert_eq!(streams.load(Ordering::SeqCst), 1);
    assert_eq!(steps.load(Ordering::SeqCst), 5);
}

#[test]
fn a_reconnect_closes_the_session_it_left_behind() {
    // One session at most: a new session after the reconnect is only admitted if the one
    // the lost connection left on the server was closed first.
    let server = start_server(false, &["--max-sessions", "1"]);
    let proxy_rt = test_runtime();
    let proxy = FreezeProxy::start(&proxy_rt, server.addr.clone());
    let mut fleet = Fleet::start(
        &proxy.addr,
        session_options(),
        client_options(Duration::from_secs(2)),
        FleetOptions::default(),
    )
    .unwrap();
    wait_for(&mut fleet, 60, "Ready", ready(0));
    fleet.step(0, vec![0.0; 2]);
    wait_for(&mut fleet, 30, "Stepped", stepped(0));
    // The reply of the next step is lost: the step runs on the server, the call hits its
    // deadline, the session stays open there.
    proxy.freeze();
    fleet.step(0, vec![0.0; 2]);
    let (down, _) = wait_for(&mut fleet, 30, "Down", |e| {
        matches!(e, Event::Down { server: 0, .. })
    });
    assert!(
        matches!(&down, Event::Down { fatal: false, error, .. } if error.contains("Timeout")),
        "{down:?}"
    );
    let (_, before) = wait_for(&mut fleet, 30, "Ready after the reconnect", ready(0));
    assert!(
        before
            .iter()
            .all(|e| !matches!(e, Event::Down { fatal: true, .. })),
        "{before:?}"
    );
    fleet.step(0, vec![0.0; 2]);
    wait_for(&mut fleet, 30, "Stepped after the reconnect", stepped(0));
    fleet.close();
    // The server's session count is back to what it was before the run: zero of one.
    open_direct(&server.addr).expect("a session of the fleet is still open");
}
