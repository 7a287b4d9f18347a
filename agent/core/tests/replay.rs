//! Replay: n-step returns at terminals and truncations (hand-worked), stacks rebuilt from single
//! frames across interleaved streams, abandoned streams, and PPE / uniform draw frequencies.
use cp3er_agent::replay::ppe_weight;
use cp3er_agent::{ObsRef, ObsSpec, Replay, Sampler, Transition};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::{BTreeMap, HashMap};

fn st(v: f32) -> [f32; 1] {
    [v]
}

/// A transition of `action` to `next_obs`.
fn tr<'a>(
    action: &'a [f32],
    reward: f32,
    discount: f32,
    next_obs: ObsRef<'a>,
    terminated: bool,
    truncated: bool,
) -> Transition<'a> {
    Transition {
        action,
        reward,
        discount,
        next_obs,
        terminated,
        truncated,
    }
}

fn obs(v: &[f32]) -> ObsRef<'_> {
    ObsRef {
        pixels: None,
        state: Some(v),
    }
}

/// Every distinct (obs -> (return, discount, next obs)) over many uniform draws.
fn table(r: &Replay, draws: usize) -> BTreeMap<i64, (f32, f32, f32)> {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut out = BTreeMap::new();
    for _ in 0..draws {
        let b = r.sample(16, &mut rng).unwrap();
        let o = Vec::<f32>::try_from(b.obs.flatten(0, -1)).unwrap();
        let re = Vec::<f32>::try_from(b.reward.flatten(0, -1)).unwrap();
        let d = Vec::<f32>::try_from(b.discount.flatten(0, -1)).unwrap();
        let n = Vec::<f32>::try_from(b.next_obs.flatten(0, -1)).unwrap();
        for i in 0..16 {
            out.insert(o[i] as i64, (re[i], d[i], n[i]));
        }
    }
    out
}

fn close(a: (f32, f32, f32), b: (f32, f32, f32)) -> bool {
    (a.0 - b.0).abs() < 1e-5 && (a.1 - b.1).abs() < 1e-6 && a.2 == b.2
}

#[test]
fn nstep_returns_at_terminal_truncation_and_env_discount() {
    let mut r = Replay::new(100, ObsSpec::state(1), 3, 1, 3, 0.9, Sampler::Uniform).unwrap();
    // Stream 0, episode A (obs 100..104): rewards 1, 2, 3, 4, terminated at the 4th step.
    // Stream 1, episode B (obs 200..202): rewards 1, 1, truncated at the 2nd step.
    // Stream 2, episode C (obs 300..304): rewards 1 each, env discounts 1, 0.5, 1, 1, running.
    r.start_episode(0, obs(&st(100.0))).unwrap();
    r.start_episode(1, obs(&st(200.0))).unwrap();
    r.start_episode(2, obs(&st(300.0))).unwrap();
    let c_disc = [1.0, 0.5, 1.0, 1.0];
    for (i, &cd) in c_disc.iter().enumerate() {
        r.push(
            0,
            tr(
                &[0.0],
                (i + 1) as f32,
                1.0,
                obs(&st(101.0 + i as f32)),
                i == 3,
                false,
            ),
        )
        .unwrap();
        if i < 2 {
            r.push(
                1,
                tr(&[0.0], 1.0, 1.0, obs(&st(201.0 + i as f32)), false, i == 1),
            )
            .unwrap();
        }
        r.push(
            2,
            tr(&[0.0], 1.0, cd, obs(&st(301.0 + i as f32)), false, false),
        )
        .unwrap();
    }
    assert_eq!(r.len(), 10);
    // A: 4 ready; B: 2 ready; C: the first 2 (the last 2 windows are incomplete).
    assert_eq!(r.num_sampleable(), 8);
    let t = table(&r, 200);
    let want: BTreeMap<i64, (f32, f32, f32)> = [
        (100, (1.0 + 0.9 * 2.0 + 0.81 * 3.0, 0.729, 103.0)), // 5.23, full window
        (101, (2.0 + 0.9 * 3.0 + 0.81 * 4.0, 0.0, 104.0)),   // 7.94, terminal inside
        (102, (3.0 + 0.9 * 4.0, 0.0, 104.0)),                // 6.6
        (103, (4.0, 0.0, 104.0)),
        (200, (1.0 + 0.9, 0.81, 202.0)), // truncated: bootstrap from the final obs
        (201, (1.0, 0.9, 202.0)),
        (300, (1.0 + 0.9 + 0.81 * 0.5, 0.729 * 0.5, 303.0)), // 2.305, 0.3645
        (301, (1.0 + 0.9 * 0.5 + 0.81 * 0.5, 0.729 * 0.5, 304.0)), // 1.855
    ]
    .into_iter()
    .collect();
    assert_eq!(
        t.keys().collect::<Vec<_>>(),
        want.keys().collect::<Vec<_>>()
    );
    for (k, v) in &want {
        assert!(close(t[k], *v), "obs {k}: got {:?}, want {v:?}", t[k]);
    }
}

#[test]
fn abandoned_stream_never_yields_incomplete_windows() {
    let mut r = Replay::new(100, ObsSpec::state(1), 1, 1, 3, 0.99, Sampler::Uniform).unwrap();
    r.start_episode(0, obs(&st(0.0))).unwrap();
    for i in 0..4 {
        r.push(
            0,
            tr(&[0.0], 1.0, 1.0, obs(&st(1.0 + i as f32)), false, false),
        )
        .unwrap();
    }
    r.abandon(0);
    assert_eq!(r.num_sampleable(), 2);
    assert!(r
        .push(0, tr(&[0.0], 1.0, 1.0, obs(&st(9.0)), false, false))
        .is_err());
    let t = table(&r, 50);
    assert_eq!(t.keys().copied().collect::<Vec<_>>(), vec![0, 1]);
    // A new episode on the same stream works as usual.
    r.start_episode(0, obs(&st(50.0))).unwrap();
    r.push(0, tr(&[0.0], 1.0, 1.0, obs(&st(51.0)), true, false))
        .unwrap();
    assert_eq!(r.num_sampleable(), 3);
}

/// The server's stacking: first frame repeated, then one frame shifted in per step.
fn server_stack(frames: &[u8], stack: usize, fl: usize) -> Vec<u8> {
    let n = frames.len() / fl;
    let mut out = Vec::new();
    for j in 0..stack {
        let idx = (n as i64 - stack as i64 + j as i64).max(0) as usize;
        out.extend_from_slice(&frames[idx * fl..(idx + 1) * fl]);
    }
    out
}

#[test]
fn stacks_are_rebuilt_from_single_frames_across_interleaved_streams() {
    stacks_case(2, 32);
}

#[test]
fn stacks_are_rebuilt_on_several_threads_for_large_batches() {
    // 64 x 9 x 64 x 64 bytes = 2.4 MB per obs tensor: the multi-threaded copy.
    stacks_case(64, 64);
}

fn stacks_case(side: usize, batch: usize) {
    let (c, h, w, stack) = (3usize, side, side, 3usize);
    let fl = c * h * w;
    let mut r = Replay::new(
        1000,
        ObsSpec::pixels(c * stack, h, w),
        stack,
        2,
        1,
        0.99,
        Sampler::Uniform,
    )
    .unwrap();
    let mut history: Vec<Vec<u8>> = vec![Vec::new(); 3];
    let mut expected: HashMap<Vec<u8>, (Vec<u8>, [f32; 2])> = HashMap::new();
    let mut prev_stack: Vec<Vec<u8>> = vec![Vec::new(); 3];
    let mut id = 0u8;
    let frame = |id: &mut u8| {
        *id = id.wrapping_add(1);
        (0..fl)
            .map(|k| id.wrapping_mul(7).wrapping_add(k as u8))
            .collect::<Vec<u8>>()
    };
    for step in 0..40 {
        for s in 0..3 {
            if step % (7 + s) == 0 {
                history[s] = frame(&mut id);
                prev_stack[s] = server_stack(&history[s], stack, fl);
                r.start_episode(
                    s,
                    ObsRef {
                        pixels: Some(&prev_stack[s]),
                        state: None,
                    },
                )
                .unwrap();
                continue;
            }
            let f = frame(&mut id);
            history[s].extend_from_slice(&f);
            let next = server_stack(&history[s], stack, fl);
            let a = [s as f32, step as f32];
            let done = step % (7 + s) == 6 + s;
            r.push(
                s,
                tr(
                    &a,
                    0.0,
                    1.0,
                    ObsRef {
                        pixels: Some(&next),
                        state: None,
                    },
                    done,
                    false,
                ),
            )
            .unwrap();
            expected.insert(prev_stack[s].clone(), (next.clone(), a));
            prev_stack[s] = next;
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let per = fl * stack;
    for _ in 0..20 {
        let b = r.sample(batch, &mut rng).unwrap();
        let want = vec![batch as i64, (c * stack) as i64, h as i64, w as i64];
        assert_eq!(b.obs.size(), want);
        let o = Vec::<u8>::try_from(b.obs.flatten(0, -1)).unwrap();
        let n = Vec::<u8>::try_from(b.next_obs.flatten(0, -1)).unwrap();
        let a = Vec::<f32>::try_from(b.action.flatten(0, -1)).unwrap();
        for i in 0..batch {
            let stack_i = &o[i * per..(i + 1) * per];
            let (next, act) = expected
                .get(stack_i)
                .expect("sampled obs is a stack the server sent");
            assert_eq!(&a[2 * i..2 * i + 2], act);
            assert_eq!(&n[i * per..(i + 1) * per], next.as_slice());
        }
    }
}

#[test]
fn evicted_frames_are_never_served() {
    // One-step episodes use two frames per transition: more than the frame store keeps.
    let mut r = Replay::new(100, ObsSpec::state(1), 1, 1, 3, 0.99, Sampler::Uniform).unwrap();
    for i in 0..300 {
        r.start_episode(i % 4, obs(&st(i as f32))).unwrap();
        r.push(
            i % 4,
            tr(&[i as f32], 1.0, 1.0, obs(&st(i as f32 + 0.5)), true, false),
        )
        .unwrap();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for _ in 0..50 {
        let b = r.sample(32, &mut rng).unwrap();
        let o = Vec::<f32>::try_from(b.obs.flatten(0, -1)).unwrap();
        let a = Vec::<f32>::try_from(b.action.flatten(0, -1)).unwrap();
        let n = Vec::<f32>::try_from(b.next_obs.flatten(0, -1)).unwrap();
        for i in 0..32 {
            assert_eq!(o[i], a[i]);
            assert_eq!(n[i], a[i] + 0.5);
            assert!(a[i] >= 200.0, "only the last 100 transitions are held");
        }
    }
}

/// Counts of draws by age dt (1 = newest) over `n` batches of 256 from a full buffer.
fn draw_counts(sampler: Sampler, cap: usize, n: usize) -> Vec<f64> {
    let mut r = Replay::new(cap, ObsSpec::state(1), 1, 1, 1, 0.99, sampler).unwrap();
    let total = 3 * cap; // wrap around the ring
    r.start_episode(0, obs(&st(0.0))).unwrap();
    for i in 0..total {
        let end = i % 10 == 9;
        r.push(
            0,
            tr(&[i as f32], 0.0, 1.0, obs(&st(i as f32 + 1.0)), end, false),
        )
        .unwrap();
        if end {
            r.start_episode(0, obs(&st(i as f32 + 1.0))).unwrap();
        }
    }
    assert_eq!(r.num_sampleable(), cap);
    let mut counts = vec![0f64; cap + 1];
    let mut rng = ChaCha8Rng::seed_from_u64(2024);
    for _ in 0..n {
        let b = r.sample(256, &mut rng).unwrap();
        for a in Vec::<f32>::try_from(b.action.flatten(0, -1)).unwrap() {
            let dt = total - a as usize;
            counts[dt] += 1.0;
        }
    }
    counts
}

fn chi_square(counts: &[f64], weights: &[f64]) -> f64 {
    let n: f64 = counts.iter().sum();
    let wsum: f64 = weights.iter().sum();
    counts
        .iter()
        .zip(weights)
        .map(|(c, w)| (c - n * w / wsum).powi(2) / (n * w / wsum))
        .sum()
}

// Chi-square critical value for 39 degrees of freedom at p = 0.001.
const CHI2_39_P001: f64 = 72.05;

#[test]
fn ppe_frequencies_follow_eq8() {
    let cap = 40;
    let counts = draw_counts(Sampler::Ppe { alpha: 2.0 }, cap, 400);
    let beta: Vec<f64> = (1..=cap as u64)
        .map(|dt| ppe_weight(dt, cap, 2.0))
        .collect();
    assert!((beta[0] - 1.0).abs() < 1e-5 && (beta[cap - 1] - 0.5).abs() < 1e-12);
    let chi = chi_square(&counts[1..], &beta);
    assert!(chi < CHI2_39_P001, "PPE chi-square {chi}");
    // The test has power: the same draws are far from uniform.
    let chi_u = chi_square(&counts[1..], &vec![1.0; cap]);
    assert!(
        chi_u > 10.0 * CHI2_39_P001,
        "PPE draws look uniform: {chi_u}"
    );
}

#[test]
fn uniform_frequencies_are_uniform() {
    let cap = 40;
    let counts = draw_counts(Sampler::Uniform, cap, 400);
    let chi = chi_square(&counts[1..], &vec![1.0; cap]);
    assert!(chi < CHI2_39_P001, "uniform chi-square {chi}");
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let mut r = Replay::new(
        10,
        ObsSpec::pixels(9, 4, 4),
        3,
        2,
        3,
        0.99,
        Sampler::Uniform,
    )
    .unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    assert!(r.sample(4, &mut rng).is_err());
    assert!(r
        .start_episode(
            0,
            ObsRef {
                pixels: Some(&[0u8; 10]),
                state: None
            }
        )
        .is_err());
    assert!(r
        .push(
            3,
            tr(&[0.0, 0.0], 0.0, 1.0, ObsRef::default(), false, false)
        )
        .is_err());
    let px = [0u8; 9 * 16];
    r.start_episode(
        0,
        ObsRef {
            pixels: Some(&px),
            state: None,
        },
    )
    .unwrap();
    assert!(r
        .push(
            0,
            tr(
                &[0.0],
                0.0,
                1.0,
                ObsRef {
                    pixels: Some(&px),
                    state: None
                },
                false,
                false
            )
        )
        .is_err());
    assert!(Replay::new(
        10,
        ObsSpec::pixels(8, 4, 4),
        3,
        2,
        3,
        0.99,
        Sampler::Uniform
    )
    .is_err());
}

#[test]
fn save_and_load_give_the_same_samples() {
    let (c, h, w, stack) = (3usize, 3usize, 3usize, 3usize);
    let fl = c * h * w;
    let mut r = Replay::new(
        50,
        ObsSpec::pixels(c * stack, h, w),
        stack,
        1,
        3,
        0.9,
        Sampler::Ppe { alpha: 2.0 },
    )
    .unwrap();
    let mut hist = Vec::new();
    for i in 0..80u32 {
        if i % 9 == 0 {
            hist = vec![i as u8; fl];
            r.start_episode(
                0,
                ObsRef {
                    pixels: Some(&server_stack(&hist, stack, fl)),
                    state: None,
                },
            )
            .unwrap();
            continue;
        }
        hist.extend(std::iter::repeat_n(i as u8, fl));
        let st = server_stack(&hist, stack, fl);
        r.push(
            0,
            tr(
                &[i as f32],
                i as f32,
                1.0,
                ObsRef {
                    pixels: Some(&st),
                    state: None,
                },
                i % 9 == 8,
                false,
            ),
        )
        .unwrap();
    }
    let dir = std::env::temp_dir().join(format!("cp3er-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("replay.bin");
    r.save(&path).unwrap();
    let l = Replay::load(&path).unwrap();
    assert_eq!(
        (l.len(), l.num_sampleable(), l.total_added()),
        (r.len(), r.num_sampleable(), r.total_added())
    );
    let (mut g1, mut g2) = (ChaCha8Rng::seed_from_u64(1), ChaCha8Rng::seed_from_u64(1));
    for _ in 0..5 {
        let (a, b) = (
            r.sample(16, &mut g1).unwrap(),
            l.sample(16, &mut g2).unwrap(),
        );
        assert!(a.obs.equal(&b.obs) && a.next_obs.equal(&b.next_obs) && a.action.equal(&b.action));
        assert!(a.reward.equal(&b.reward) && a.discount.equal(&b.discount));
    }
    let bytes = std::fs::read(&path).unwrap();
    let mut bad = bytes.clone();
    let n = bad.len();
    bad[n - 100] ^= 1;
    std::fs::write(&path, &bad).unwrap();
    assert!(Replay::load(&path)
        .err()
        .unwrap()
        .to_string()
        .contains("checksum"));
    std::fs::write(&path, &bytes[..n - 7]).unwrap();
    assert!(Replay::load(&path).is_err());
    let _ = std::fs::remove_dir_all(&dir);
}
