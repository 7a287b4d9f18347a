//! The learner's phases against a fake env: the update schedule, the stop flag, acting between
//! updates, exploration, what the replay stores, and a resume.
use super::*;
use crate::eval::to_env_actions;
use crate::ObsChoice;
use cp3er_agent::noise::rng_from_seed;
use cp3er_agent::{new_algorithm, Algo};

const LOW: [f64; 2] = [0.0, -5.0];
const HIGH: [f64; 2] = [10.0, -3.0];

fn cfg(algo: Algo) -> Config {
    let mut c = Config::preset("tiny").unwrap();
    c.algo = algo;
    c.method.batch_size = 4;
    c.schedule.seed_frames = 20;
    c.schedule.exploration_frames = 40;
    c.schedule.update_every_steps = 2;
    c.schedule.action_repeat = 2;
    c.method.nstep = 1;
    c.method.replay_capacity = 1000;
    c
}

fn state(x: f32) -> Observation {
    Observation {
        state: vec![x, 1.0 - x],
        ..Default::default()
    }
}

fn learner(cfg: &Config) -> Learner {
    let agent = new_algorithm(cfg, ObsSpec::state(2), 2, Device::Cpu, 1).unwrap();
    let mut l = Learner::new(
        cfg,
        agent,
        Counters::default(),
        rng_from_seed(3),
        Device::Cpu,
    )
    .unwrap();
    l.replay.start_episode(0, obs_ref(&state(0.0))).unwrap();
    l
}

/// A fake env: the next state is the first env action; episodes of 7 steps.
fn timestep(step: u64, env_action: &[f32]) -> Timestep {
    let last = (step + 1).is_multiple_of(7);
    Timestep {
        step_type: if last { StepType::Last } else { StepType::Mid } as i32,
        observation: Some(state(env_action[0])),
        reward: env_action[0],
        discount: 1.0,
        truncated: last,
        reset_observation: last.then(|| state(0.0)),
        ..Default::default()
    }
}

/// The observation the env acts on after `t`: the reset one after an episode's last step.
fn next_obs(t: &Timestep) -> Observation {
    match &t.reset_observation {
        Some(o) => o.clone(),
        None => t.observation.clone().unwrap_or_default(),
    }
}

/// Policy-space actions, the same mapped to the env's bounds, and the update count after them.
type Trace = Vec<(Vec<f32>, Vec<f32>, u64)>;

/// `n` iterations of the loop's phases for one env: act, update, store.
fn run(l: &mut Learner, obs: &mut Observation, n: usize) -> Trace {
    let stop = AtomicBool::new(false);
    (0..n)
        .map(|_| {
            let policy = l.act(&[&*obs]).unwrap();
            let mut env = policy.clone();
            to_env_actions(&mut env, &LOW, &HIGH);
            assert!(l.update(&stop, None).unwrap().is_none());
            let t = timestep(l.c.step, &env);
            l.store(0, &policy, &t).unwrap();
            *obs = next_obs(&t);
            (policy, env, l.c.updates)
        })
        .collect()
}

#[test]
fn updates_wait_for_the_seed_frames_then_one_per_update_every_steps() {
    for algo in [Algo::Cp3er, Algo::Drqv2] {
        let cfg = cfg(algo);
        let mut l = learner(&cfg);
        let mut obs = state(0.0);
        let trace = run(&mut l, &mut obs, 60);
        // 20 seed frames = 10 agent steps (and min_replay = 10 transitions): the update of
        // iteration i runs before its store, so iterations 0..10 update nothing, and the
        // owed count is held at one meanwhile: iteration 10 runs exactly one update.
        assert!(
            trace[..10].iter().all(|(_, _, u)| *u == 0),
            "{algo:?}: {trace:?}"
        );
        assert_eq!(trace[10].2, 1, "{algo:?}");
        // Then one update per 2 stored transitions (one owed update carried over).
        assert_eq!(trace[59].2 - trace[19].2, 20, "{algo:?}");
        assert_eq!(l.agent.num_updates(), l.c.updates);
        assert_eq!((l.c.step, l.c.frame), (60, 120));
    }
}

#[test]
fn the_owed_update_loop_stops_at_the_stop_flag() {
    let cfg = cfg(Algo::Cp3er);
    let mut l = learner(&cfg);
    let mut obs = state(0.0);
    run(&mut l, &mut obs, 30);
    l.c.owed = 50.0;
    let before = l.c.updates;
    assert!(l.update(&AtomicBool::new(true), None).unwrap().is_none());
    assert_eq!(
        l.c.updates, before,
        "updates ran after the stop flag was set"
    );
    assert_eq!(l.c.owed, 50.0);
}

/// One env that answers each action at the next `arrived`, and is offered for acting until it
/// has stored `limit` steps.
struct FakeEnvs {
    obs: Observation,
    sent: Option<Vec<f32>>,
    step: u64,
    stored: u64,
    limit: u64,
    calls: u64,
}

impl Offer for FakeEnvs {
    fn arrived(&mut self) -> Result<Option<Vec<Arrival>>> {
        self.calls += 1;
        let Some(action) = self.sent.take() else {
            return Ok(None);
        };
        let mut env = action.clone();
        to_env_actions(&mut env, &LOW, &HIGH);
        let t = timestep(self.step, &env);
        self.obs = next_obs(&t);
        self.step += 1;
        self.stored += 1;
        Ok(Some(vec![Arrival::Step {
            stream: 0,
            action,
            t,
            end: None,
        }]))
    }

    fn to_act(&mut self, _frame: u64) -> Vec<&Observation> {
        if self.stored < self.limit {
            vec![&self.obs]
        } else {
            vec![]
        }
    }

    fn send(&mut self, policy: Vec<f32>) {
        self.sent = Some(policy);
    }
}

#[test]
fn what_is_stored_between_updates_owes_its_updates_in_the_same_phase() {
    // The multi-server loop stores replies and acts between updates: the transitions
    // stored there owe their 1 / update_every_steps like any other, and are paid before
    // the phase returns, so the updates per transition stay those of a phase without envs.
    let cfg = cfg(Algo::Cp3er);
    let mut l = learner(&cfg);
    let mut obs = state(0.0);
    run(&mut l, &mut obs, 30); // past the gates
    let (before, owed0) = (l.c.updates, l.c.owed);
    l.c.owed += 2.0;
    let sent = l.act(&[&obs]).unwrap();
    let mut envs = FakeEnvs {
        obs,
        sent: Some(sent),
        step: l.c.step,
        stored: 0,
        limit: 5,
        calls: 0,
    };
    let stop = AtomicBool::new(false);
    assert!(l
        .update(&stop, Some(&mut envs as &mut dyn Offer))
        .unwrap()
        .is_none());
    let done = l.c.updates - before;
    let owed = owed0 + 2.0 + envs.stored as f64 / cfg.schedule.update_every_steps as f64;
    assert_eq!(done, owed.floor() as u64, "{} stored", envs.stored);
    assert!(
        envs.stored >= 2 && l.c.owed < 1.0,
        "{} stored, {} owed",
        envs.stored,
        l.c.owed
    );
    // Offered before every update but the first.
    assert_eq!(envs.calls, done - 1);
}

#[test]
fn exploration_is_uniform_in_the_box_then_the_policy_acts() {
    let cfg = {
        let mut c = cfg(Algo::Cp3er);
        c.schedule.exploration_frames = 4000;
        c
    };
    let mut l = learner(&cfg);
    let obs = state(0.5);
    let mut xs = Vec::new();
    for _ in 0..1000 {
        xs.extend(l.act(&[&obs]).unwrap());
    }
    let n = xs.len() as f64;
    let mean = xs.iter().map(|&x| x as f64).sum::<f64>() / n;
    let var = xs.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
    assert!(xs.iter().all(|x| (-1.0..=1.0).contains(x)));
    // U[-1, 1]: mean 0, variance 1/3 (standard errors 0.013 and 0.006 for 2000 draws).
    assert!(
        mean.abs() < 0.05 && (var - 1.0 / 3.0).abs() < 0.03,
        "mean {mean} var {var}"
    );
    // Past the exploration frames the loop's RNG is not drawn from: the algorithm acts.
    l.c.frame = cfg.schedule.exploration_frames;
    let before = rng_state(&l.rng);
    l.act(&[&obs]).unwrap();
    assert_eq!(rng_state(&l.rng), before);
}

#[test]
fn the_replay_stores_policy_space_actions_and_the_env_gets_its_bounds() {
    for frame in [0, 1000] {
        let cfg = cfg(Algo::Cp3er);
        let mut l = learner(&cfg);
        l.c.frame = frame; // uniform exploration, then the policy's own actions
        let mut obs = state(0.0);
        let trace = run(&mut l, &mut obs, 40);
        let mut policy = Vec::new();
        for (p_acts, e_acts, _) in &trace {
            for (i, (p, e)) in p_acts.iter().zip(e_acts).enumerate() {
                let (lo, hi) = (LOW[i % 2] as f32, HIGH[i % 2] as f32);
                assert!((-1.0..=1.0).contains(p));
                assert!((lo..=hi).contains(e), "env action {e} outside [{lo}, {hi}]");
                let want = lo + (p + 1.0) * 0.5 * (hi - lo);
                assert!((e - want).abs() < 1e-5);
            }
            policy.push(p_acts.clone());
        }
        let b = l.replay.sample(32, &mut rng_from_seed(1)).unwrap();
        let stored = Vec::<f32>::try_from(b.action.flatten(0, -1)).unwrap();
        for a in stored.chunks(2) {
            assert!(
                policy.iter().any(|p| p == a),
                "replay action {a:?} was never a policy action"
            );
        }
    }
}

#[test]
fn a_resumed_learner_continues_exactly_as_the_uninterrupted_one() {
    for algo in [Algo::Cp3er, Algo::Drqv2] {
        let cfg = {
            let mut c = cfg(algo);
            c.drqv2.stddev_schedule = "linear(1.0,0.1,100)".into();
            c
        };
        let dir = std::env::temp_dir().join(format!(
            "cp3er-resume-{}-{}",
            std::process::id(),
            algo.key()
        ));
        std::fs::create_dir_all(&dir).unwrap();
        let info = RunInfo {
            task: "test".into(),
            seed: 1,
            obs: ObsChoice::State,
            image_size: 84,
            envs_per_server: 1,
            servers: String::new(),
            save_replay: true,
            render_quality: crate::RenderChoice::Suite,
            preset: cfg.name.clone(),
            preset_version: cfg.preset_version,
            version: "test".into(),
        };
        // Checkpoint at an episode's end (35 = 5 x 7 steps): a resumed run restarts the
        // episodes in progress, so the two runs see the same episodes from here on.
        let mut l = learner(&cfg);
        let mut obs = state(0.0);
        run(&mut l, &mut obs, 35);
        l.save(&info, &dir.join("ckpt.safetensors")).unwrap();
        l.replay.save(dir.join("replay.bin")).unwrap();
        let mut obs2 = obs.clone();
        let a = run(&mut l, &mut obs, 25);

        let (agent, c, rng) = Learner::load(&dir.join("ckpt.safetensors"), Device::Cpu).unwrap();
        let mut r = Learner::new(&cfg, agent, c, rng, Device::Cpu).unwrap();
        r.restore_replay(Replay::load(dir.join("replay.bin")).unwrap());
        r.replay.start_episode(0, obs_ref(&obs2)).unwrap();
        let b = run(&mut r, &mut obs2, 25);
        assert_eq!(
            a, b,
            "{algo:?}: actions or update counts differ after the resume"
        );
        assert_eq!(l.c, r.c, "{algo:?}");
        assert_eq!(rng_state(&l.rng), rng_state(&r.rng));
        let (x, y) = (
            l.replay.sample(8, &mut l.rng).unwrap(),
            r.replay.sample(8, &mut r.rng).unwrap(),
        );
        assert!(x.obs.equal(&y.obs) && x.action.equal(&y.action));
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[test]
fn an_episode_end_keeps_its_row_and_closes_the_window() {
    let cfg = cfg(Algo::Cp3er);
    let mut l = learner(&cfg);
    l.c.frame = 1000; // the policy acts: the window counts its actions
    let mut obs = state(0.0);
    let mut arrived = Vec::new();
    for step in 0..7 {
        let action = l.act(&[&obs]).unwrap();
        let t = timestep(step, &action);
        obs = next_obs(&t);
        let end = (step == 6).then_some(Episode {
            ret: 1.5,
            success: true,
            wall: 2.0,
        });
        arrived.push(Arrival::Step {
            stream: 0,
            action,
            t,
            end,
        });
    }
    l.receive(arrived).unwrap();
    let f = l.take_finished();
    assert_eq!(f.len(), 1);
    assert_eq!((f[0].c.episodes, f[0].c.step), (1, 7));
    assert_eq!(f[0].episode.ret, 1.5);
    assert!(f[0].window.row().contains_key("action_std"));
    assert!(!l.window().row().contains_key("action_std"));
    assert!(l.take_finished().is_empty());
}
