//! The releases' per-task settings of the DeepMind Control tasks, applied on top of a preset.
//!
//! Source: facebookresearch/drqv2 `cfgs/task/{easy,medium,hard}.yaml` and `cfgs/task/<task>.yaml`
//! (commit c0c650b, 2022-03-21), which jzndd/CP3ER `cfgs/task/*.yaml` (commit 1c63a42,
//! 2024-11-10) copies, with dog_* and two more tasks added to the hard group:
//!
//! | group | tasks | release `num_train_frames` | DrQ-v2 `stddev_schedule` |
//! |---|---|---|---|
//! | easy | walker_walk, walker_stand, finger_spin, cartpole_balance(_sparse), cartpole_swingup, cup_catch (`ball_in_cup_catch`), hopper_stand, pendulum_swingup | 1.1M | `linear(1.0,0.1,100000)` |
//! | medium | every other task of the suite | 3.1M | `linear(1.0,0.1,500000)` |
//! | hard | humanoid_*, dog_*, and (jzndd/CP3ER only) acrobot_swingup_sparse, manipulator_bring_ball | 30.1M | `linear(1.0,0.1,2000000)` |
//!
//! Per-task lines of the same files: every hard task sets `lr: 8e-5` and `feature_dim: 100` (the
//! paper's DMC-hard column); walker_walk, walker_stand and walker_run set `nstep: 1` and
//! `batch_size: 512`; quadruped_run sets `replay_buffer_size: 100000`. (jzndd/CP3ER comments the
//! schedules out, "actually not used in CP3ER": they are the DrQ-v2 baseline's, and only
//! `algo = drqv2` reads `stddev_schedule`.)
//!
//! What is NOT applied: the release's training frames. The paper's budgets stay the presets'
//! (dmc-medium 2M, the paper's plots; dmc-hard 5M, the paper's text; the spec's hyperparameter
//! table gives the release's 3.1M and 30.1M as release-only): [`TaskSettings::release_train_frames`]
//! records them for reference.
//!
//! Which preset takes which settings ([`apply`]):
//! - `dmc-medium`, `dmc-hard` (the paper's presets): all of them.
//! - `dmc-cpu`: the schedule, n-step, replay capacity and feature_dim; NOT `batch_size` 512 (four
//!   times the CPU cost of an update: it keeps 128) and NOT `lr` 8e-5 (it keeps its measured 3e-4),
//!   both CPU deviations.
//! - `metaworld`, `tiny` and any other name: none (Meta-World tasks have no group; `tiny` is a
//!   size for tests, whose point is its sizes).
use crate::Config;

/// A DMC task's group in the releases' `cfgs/task/*.yaml`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum TaskGroup {
    /// `easy.yaml`: 1.1M frames, DrQ-v2 noise `linear(1.0,0.1,100000)`.
    Easy,
    /// `medium.yaml`: 3.1M frames, DrQ-v2 noise `linear(1.0,0.1,500000)`.
    Medium,
    /// `hard.yaml`: 30.1M frames, DrQ-v2 noise `linear(1.0,0.1,2000000)`, lr 8e-5, feature_dim 100.
    Hard,
}

impl TaskGroup {
    /// The group's name as in the release (`easy`, `medium`, `hard`).
    pub fn key(self) -> &'static str {
        match self {
            TaskGroup::Easy => "easy",
            TaskGroup::Medium => "medium",
            TaskGroup::Hard => "hard",
        }
    }
}

/// Every task of `dm_control.suite.ALL_TASKS` (dm_control 1.0), as `<domain>_<task>`.
const DMC_TASKS: [&str; 51] = [
    "acrobot_swingup",
    "acrobot_swingup_sparse",
    "ball_in_cup_catch",
    "cartpole_balance",
    "cartpole_balance_sparse",
    "cartpole_swingup",
    "cartpole_swingup_sparse",
    "cartpole_three_poles",
    "cartpole_two_poles",
    "cheetah_run",
    "dog_fetch",
    "dog_run",
    "dog_stand",
    "dog_trot",
    "dog_walk",
    "finger_spin",
    "finger_turn_easy",
    "finger_turn_hard",
    "fish_swim",
    "fish_upright",
    "hopper_hop",
    "hopper_stand",
    "humanoid_CMU_run",
    "humanoid_CMU_stand",
    "humanoid_CMU_walk",
    "humanoid_run",
    "humanoid_run_pure_state",
    "humanoid_stand",
    "humanoid_walk",
    "lqr_lqr_2_1",
    "lqr_lqr_6_2",
    "manipulator_bring_ball",
    "manipulator_bring_peg",
    "manipulator_insert_ball",
    "manipulator_insert_peg",
    "pendulum_swingup",
    "point_mass_easy",
    "point_mass_hard",
    "quadruped_escape",
    "quadruped_fetch",
    "quadruped_run",
    "quadruped_walk",
    "reacher_easy",
    "reacher_hard",
    "stacker_stack_2",
    "stacker_stack_4",
    "swimmer_swimmer15",
    "swimmer_swimmer6",
    "walker_run",
    "walker_stand",
    "walker_walk",
];

/// The easy group (drqv2 `cfgs/task/easy.yaml` users; `cup_catch` is the suite's `ball_in_cup_catch`).
const EASY: [&str; 9] = [
    "walker_walk",
    "walker_stand",
    "finger_spin",
    "cartpole_balance",
    "cartpole_balance_sparse",
    "cartpole_swingup",
    "ball_in_cup_catch",
    "hopper_stand",
    "pendulum_swingup",
];

/// Hard tasks outside humanoid_* and dog_* (jzndd/CP3ER `cfgs/task/<task>.yaml` only).
const HARD_EXTRA: [&str; 2] = ["acrobot_swingup_sparse", "manipulator_bring_ball"];

/// The suite task of a task name: `dmc/walker_walk` or `walker_walk` gives `walker_walk`; a
/// name of another family (`metaworld/...`, `gym/...`) or not in the suite gives None.
fn dmc_task(task: &str) -> Option<&str> {
    let name = match task.split_once('/') {
        Some(("dmc", rest)) => rest,
        Some(_) => return None,
        None => task,
    };
    DMC_TASKS.contains(&name).then_some(name)
}

/// The group of a DMC task (`dmc/<domain>_<task>`), or None for a name that is not a task of the
/// suite.
pub fn group(task: &str) -> Option<TaskGroup> {
    let name = dmc_task(task)?;
    Some(
        if name.starts_with("humanoid_") || name.starts_with("dog_") || HARD_EXTRA.contains(&name) {
            TaskGroup::Hard
        } else if EASY.contains(&name) {
            TaskGroup::Easy
        } else {
            TaskGroup::Medium
        },
    )
}

/// The paper preset of a task when none is named: `dmc-hard` for the hard group, `metaworld` for
/// `metaworld/` tasks, else `dmc-medium` (the paper has no easy column; its DMC-medium
/// hyperparameters are the DMC defaults).
pub fn default_preset(task: &str) -> &'static str {
    if task.starts_with("metaworld/") {
        "metaworld"
    } else if group(task) == Some(TaskGroup::Hard) {
        "dmc-hard"
    } else {
        "dmc-medium"
    }
}

/// The release's settings of one DMC task.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct TaskSettings {
    /// The suite task, e.g. `walker_walk`.
    pub task: String,
    /// Its group.
    pub group: TaskGroup,
    /// The release's `num_train_frames` (recorded, not applied: see the module doc).
    pub release_train_frames: u64,
    /// DrQ-v2's `stddev_schedule` of the group.
    pub stddev_schedule: &'static str,
    /// `lr` (hard tasks).
    pub lr: Option<f64>,
    /// `feature_dim` (hard tasks).
    pub feature_dim: Option<usize>,
    /// `nstep` (walker tasks).
    pub nstep: Option<usize>,
    /// `batch_size` (walker tasks).
    pub batch_size: Option<usize>,
    /// `replay_buffer_size` (quadruped_run).
    pub replay_capacity: Option<usize>,
}

/// The release's settings of a DMC task, or None for a name that is not a task of the suite.
pub fn settings(task: &str) -> Option<TaskSettings> {
    let name = dmc_task(task)?;
    let group = group(task)?;
    let (release_train_frames, stddev_schedule) = match group {
        TaskGroup::Easy => (1_100_000, "linear(1.0,0.1,100000)"),
        TaskGroup::Medium => (3_100_000, "linear(1.0,0.1,500000)"),
        TaskGroup::Hard => (30_100_000, "linear(1.0,0.1,2000000)"),
    };
    let hard = group == TaskGroup::Hard;
    let walker = matches!(name, "walker_walk" | "walker_stand" | "walker_run");
    Some(TaskSettings {
        task: name.to_string(),
        group,
        release_train_frames,
        stddev_schedule,
        lr: hard.then_some(8e-5),
        feature_dim: hard.then_some(100),
        nstep: walker.then_some(1),
        batch_size: walker.then_some(512),
        replay_capacity: (name == "quadruped_run").then_some(100_000),
    })
}

/// What [`apply`] did to a config, for the log and `cp3er config`.
#[derive(Clone, Debug, PartialEq)]
pub enum Applied {
    /// The task's settings were applied; the fields changed, as `field = value` lines, and
    /// those the preset keeps (the CPU deviations of `dmc-cpu`).
    Task {
        settings: TaskSettings,
        changed: Vec<String>,
        kept: Vec<String>,
    },
    /// The task (named) is not in the suite: no per-task settings.
    UnknownTask(String),
    /// The preset (named) takes no per-task settings (see the module doc).
    NotForPreset(String),
    /// A `--config` file is taken as given: no per-task settings are added to it.
    ConfigFile,
}

impl std::fmt::Display for Applied {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Applied::Task {
                settings,
                changed,
                kept,
            } => {
                write!(
                    f,
                    "per-task settings of {} (group {}; facebookresearch/drqv2 cfgs/task): {}",
                    settings.task,
                    settings.group.key(),
                    if changed.is_empty() {
                        "nothing changed".to_string()
                    } else {
                        changed.join(", ")
                    }
                )?;
                if !kept.is_empty() {
                    write!(f, "; kept (CPU deviations): {}", kept.join(", "))?;
                }
                Ok(())
            }
            Applied::UnknownTask(t) => {
                write!(
                    f,
                    "no per-task settings: {t} is not a task of the DMC suite"
                )
            }
            Applied::NotForPreset(p) => write!(f, "no per-task settings for the {p} preset"),
            Applied::ConfigFile => {
                write!(f, "no per-task settings: a --config file is taken as given")
            }
        }
    }
}

/// Applies the release's settings of `task` to `cfg` as the preset named by `cfg.name` takes
/// them (see the module doc). The training frames are never changed.
pub fn apply(cfg: &mut Config, task: &str) -> Applied {
    let paper = matches!(cfg.name.as_str(), "dmc-medium" | "dmc-hard");
    let cpu = cfg.name == "dmc-cpu";
    if !paper && !cpu {
        return Applied::NotForPreset(cfg.name.clone());
    }
    let Some(s) = settings(task) else {
        return Applied::UnknownTask(task.to_string());
    };
    let mut changed = Vec::new();
    if cfg.drqv2.stddev_schedule != s.stddev_schedule {
        cfg.drqv2.stddev_schedule = s.stddev_schedule.to_string();
        changed.push(format!("stddev_schedule = {:?}", s.stddev_schedule));
    }
    changed.extend(swap("nstep", &mut cfg.method.nstep, s.nstep));
    changed.extend(swap(
        "feature_dim",
        &mut cfg.method.feature_dim,
        s.feature_dim,
    ));
    changed.extend(swap(
        "replay_capacity",
        &mut cfg.method.replay_capacity,
        s.replay_capacity,
    ));
    let mut kept = Vec::new();
    if paper {
        changed.extend(swap("batch_size", &mut cfg.method.batch_size, s.batch_size));
        changed.extend(swap("lr", &mut cfg.method.lr, s.lr));
    } else {
        kept.extend(keep("batch_size", cfg.method.batch_size, s.batch_size));
        kept.extend(keep("lr", cfg.method.lr, s.lr));
    }
    Applied::Task {
        settings: s,
        changed,
        kept,
    }
}

/// Sets `*field` to `value` when given and different: `name = value` when it changed.
fn swap<T>(name: &str, field: &mut T, value: Option<T>) -> Option<String>
where
    T: PartialEq + Copy + std::fmt::Display,
{
    let v = value.filter(|v| v != field)?;
    *field = v;
    Some(format!("{name} = {v}"))
}

/// `name = kept (release value)` when the release's `value` differs from the preset's `kept`.
fn keep<T: PartialEq + std::fmt::Display>(name: &str, kept: T, value: Option<T>) -> Option<String> {
    let v = value.filter(|v| *v != kept)?;
    Some(format!("{name} = {kept} (release {v})"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn groups_follow_the_release_files() {
        assert_eq!(group("dmc/walker_walk"), Some(TaskGroup::Easy));
        assert_eq!(group("dmc/ball_in_cup_catch"), Some(TaskGroup::Easy));
        assert_eq!(group("dmc/cheetah_run"), Some(TaskGroup::Medium));
        assert_eq!(group("dmc/walker_run"), Some(TaskGroup::Medium));
        assert_eq!(group("dmc/quadruped_walk"), Some(TaskGroup::Medium));
        assert_eq!(group("dmc/dog_run"), Some(TaskGroup::Hard));
        assert_eq!(group("dmc/humanoid_walk"), Some(TaskGroup::Hard));
        assert_eq!(group("dmc/acrobot_swingup_sparse"), Some(TaskGroup::Hard));
        assert_eq!(group("dmc/cheetah_runn"), None);
        assert_eq!(group("metaworld/reach-v3"), None);
        assert_eq!(group("gym/Pendulum-v1"), None);
        assert_eq!(EASY.iter().filter(|t| DMC_TASKS.contains(t)).count(), 9);
    }

    #[test]
    fn the_default_preset_follows_the_group() {
        assert_eq!(default_preset("dmc/dog_walk"), "dmc-hard");
        assert_eq!(default_preset("dmc/humanoid_run"), "dmc-hard");
        assert_eq!(default_preset("dmc/walker_walk"), "dmc-medium");
        assert_eq!(default_preset("metaworld/hammer-v3"), "metaworld");
        assert_eq!(default_preset("gym/Pendulum-v1"), "dmc-medium");
    }

    #[test]
    fn the_cpu_preset_keeps_its_batch_and_lr() {
        let mut c = Config::preset("dmc-cpu").unwrap();
        let applied = apply(&mut c, "dmc/walker_walk").to_string();
        assert_eq!((c.method.nstep, c.method.batch_size), (1, 128));
        assert!(
            applied.contains("kept (CPU deviations): batch_size = 128 (release 512)"),
            "{applied}"
        );
        let mut c = Config::preset("dmc-cpu").unwrap();
        apply(&mut c, "dmc/dog_run");
        assert_eq!((c.method.lr, c.method.feature_dim), (3e-4, 100));
        let mut t = Config::preset("tiny").unwrap();
        assert_eq!(
            apply(&mut t, "dmc/walker_walk"),
            Applied::NotForPreset("tiny".into())
        );
        assert_eq!(t, Config::preset("tiny").unwrap());
    }

    #[test]
    fn frames_are_the_papers() {
        for (preset, task) in [
            ("dmc-medium", "dmc/finger_spin"),
            ("dmc-hard", "dmc/dog_run"),
        ] {
            let mut c = Config::preset(preset).unwrap();
            let frames = c.schedule.num_train_frames;
            apply(&mut c, task);
            assert_eq!(c.schedule.num_train_frames, frames, "{preset} {task}");
        }
    }
}
