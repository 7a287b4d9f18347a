//! `Connection` against a real server: sessions are drawn with the render quality they ask for,
//! and newest-frame and packed sessions give the learner the timesteps of plain sessions.
use cp3er_fleet::proto::env_service_client::EnvServiceClient;
use cp3er_fleet::proto::{ObservationKind, RenderQuality, StepRequest, Timestep};
use cp3er_fleet::{Connection, SessionOptions};
use cp3er_fleet_testing::server::start_server;
use cp3er_fleet_testing::{client_options, test_runtime};
use std::time::Duration;

/// `--render-quality` reaches the server: each session echoes the quality it asked for,
/// and the fast frames of the same seed differ from the suite's.
#[test]
fn sessions_are_drawn_with_the_render_quality_they_ask_for() {
    let server = start_server(false, &["--workers", "1"]);
    let rt = test_runtime();
    rt.block_on(async {
        let copts = client_options(Duration::from_secs(60));
        let mut c = Connection::connect(&server.addr, &copts).await.unwrap();
        let mut first = vec![];
        for q in [RenderQuality::Suite, RenderQuality::Fast] {
            let o = SessionOptions {
                task: "dmc/cartpole_balance".into(),
                num_envs: 1,
                seed: 3,
                frame_stack: 3,
                action_repeat: 2,
                image_size: 16,
                observations: ObservationKind::Pixels,
                newest_frame_only: true,
                packed_timesteps: true,
                render_quality: q,
            };
            let s = c.open(&o, 5).await.unwrap();
            assert_eq!(s.render_quality, q as i32);
            let t = c.reset(&s.session_id).await.unwrap();
            first.push(t[0].observation.as_ref().unwrap().pixels.clone());
        }
        assert_eq!(first[0].len(), first[1].len());
        assert_ne!(first[0], first[1]);
    });
}

/// A newest-frame session through `Connection` gives the learner, byte for byte, the
/// stacks of a whole-stack session with the same seed and actions, across an autoreset, on
/// both the wire's sizes: one frame per observation against the whole stack.
#[test]
fn newest_frame_sessions_give_the_stacks_of_whole_stack_sessions() {
    let server = start_server(false, &[]);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let copts = client_options(Duration::from_secs(60));
        let mut c = Connection::connect(&server.addr, &copts).await.unwrap();
        let mut raw = EnvServiceClient::connect(format!("http://{}", server.addr))
            .await
            .unwrap();
        let o = |newest| SessionOptions {
            task: "dmc/cartpole_balance".into(),
            num_envs: 2,
            seed: 3,
            frame_stack: 3,
            action_repeat: 16, // 63-step episodes
            image_size: 16,
            observations: ObservationKind::Pixels,
            newest_frame_only: newest,
            // (the raw wire below reads `timesteps`)
            packed_timesteps: false,
            render_quality: RenderQuality::Fast, // cheap frames: the test compares two sessions of one quality
        };
        let (whole, newest) = (
            c.open(&o(false), 5).await.unwrap(),
            c.open(&o(true), 5).await.unwrap(),
        );
        assert!(!whole.newest_frame_only && newest.newest_frame_only);
        let pix = |t: &Timestep| t.observation.as_ref().map(|o| o.pixels.clone());
        let rpix = |t: &Timestep| t.reset_observation.as_ref().map(|o| o.pixels.clone());
        let w = c.reset(&whole.session_id).await.unwrap();
        let n = c.reset(&newest.session_id).await.unwrap();
        assert_eq!(
            w.iter().map(pix).collect::<Vec<_>>(),
            n.iter().map(pix).collect::<Vec<_>>()
        );
        let (mut ends, mut wire) = (0, 0usize);
        for i in 0..65 {
            let a = vec![(i as f32 * 0.37).sin(), (i as f32 * 0.71).cos()];
            let w = c.step(&whole.session_id, vec![], a.clone()).await.unwrap();
            // the same step of the newest-frame session as it comes off the wire
            let req = StepRequest {
                session_id: newest.session_id.clone(),
                actions: a.clone(),
                ..Default::default()
            };
            let sent = raw.step(req).await.unwrap().into_inner().timesteps;
            wire = sent
                .iter()
                .map(|t| pix(t).map_or(0, |p| p.len()))
                .max()
                .unwrap_or(0);
            // ... and the stacks the connection rebuilds from it
            let n = c.timesteps(&newest.session_id, sent, None).unwrap();
            assert_eq!(w.len(), 2);
            for (x, y) in w.iter().zip(&n) {
                assert_eq!(pix(x), pix(y), "step {i} env {}", x.env_id);
                assert_eq!(pix(y).map(|p| p.len()), Some(9 * 16 * 16));
                assert_eq!(rpix(x), rpix(y));
                ends += usize::from(x.reset_observation.is_some());
            }
        }
        assert_eq!(ends, 2);
        assert_eq!(wire, 3 * 16 * 16, "one frame per env on the wire");
    });
}

/// A packed session (`packed_timesteps`, newest-frame) through `Connection` gives the
/// learner the very `Timestep`s of an unpacked whole-stack session with the same seeds and
/// actions: pixels, states, rewards, discounts, flags, infos, truncation reasons and reset
/// observations, across autoresets, a step exception, a render exception and a failed
/// autoreset (test/faulty), on a server whose sessions are split over 2 worker processes,
/// with env ids in and out of shard order.
#[test]
fn packed_sessions_give_the_timesteps_of_unpacked_sessions() {
    let server = start_server(true, &["--workers", "2"]);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let copts = client_options(Duration::from_secs(60));
        let mut c = Connection::connect(&server.addr, &copts).await.unwrap();
        let o = |packed| SessionOptions {
            task: "test/faulty".into(),
            num_envs: 4,
            seed: 3,
            frame_stack: 3,
            action_repeat: 16, // 63-step episodes
            image_size: 16,
            observations: ObservationKind::PixelsAndState,
            newest_frame_only: packed,
            packed_timesteps: packed,
            render_quality: RenderQuality::Fast, // cheap frames: the test compares two sessions of one quality
        };
        let (plain, packed) = (
            c.open(&o(false), 5).await.unwrap(),
            c.open(&o(true), 5).await.unwrap(),
        );
        assert!(!plain.packed_timesteps && packed.packed_timesteps);
        // env 1 raises in step at env step 3, env 2 in render at 16, env 3's autoreset
        // raises after its episode ends at env step 7 (see env-server/tests/fixtures/test_tasks.py)
        let base = 7_000_000;
        let seeds = vec![5, base + 103, base + 216, base + 407];
        let w = c
            .reset_seeded(&plain.session_id, seeds.clone())
            .await
            .unwrap();
        let p = c.reset_seeded(&packed.session_id, seeds).await.unwrap();
        assert_eq!(w, p);
        let (mut ends, mut reasons) = (0, std::collections::BTreeSet::new());
        for i in 0..66 {
            let a = (0..4)
                .map(|e| ((i * 4 + e) as f32 * 0.37).sin())
                .collect::<Vec<_>>();
            // every 10th step: envs 3, 0 and 1 only, across the two shards out of order
            let (ids, a) = if i % 10 == 5 {
                (vec![3, 0, 1], a[..3].to_vec())
            } else {
                (vec![], a)
            };
            let w = c
                .step(&plain.session_id, ids.clone(), a.clone())
                .await
                .unwrap();
            let p = c.step(&packed.session_id, ids.clone(), a).await.unwrap();
            assert_eq!(w, p, "step {i}");
            if !ids.is_empty() {
                assert_eq!(p.iter().map(|t| t.env_id).collect::<Vec<_>>(), ids);
            }
            for t in &p {
                ends += usize::from(t.reset_observation.is_some());
                if let Some(r) = t.truncation_reason.split(':').next() {
                    reasons.insert(r.to_string());
                }
            }
        }
        assert!(ends >= 6, "{ends} autoresets");
        assert!(
            reasons.contains("error") && reasons.contains("time_limit"),
            "{reasons:?}"
        );
    });
}
