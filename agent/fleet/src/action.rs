//! The action spec a continuous-control learner (CP3ER, DrQ-v2) can act in, or an error that
//! names the task, its dtype and what is needed.
use anyhow::{bail, Result};
use cp3er_proto::{DType, OpenSessionResponse, TensorSpec};

/// The action spec of a session, when CP3ER / DrQ-v2 can act in it: float32 (continuous)
/// actions, which their policies (tanh, then scaled to the bounds) produce. A task with integer
/// actions (Discrete / MultiDiscrete, DTYPE_INT64) or another dtype is refused with an error
/// naming the task, the dtype and what is needed.
pub fn continuous_action_spec(session: &OpenSessionResponse) -> Result<TensorSpec> {
    let task = session
        .task
        .as_ref()
        .map(|t| t.name.as_str())
        .unwrap_or("<unnamed task>");
    let Some(spec) = session.action_spec.clone() else {
        bail!("task {task}: the server sent no action spec (OpenSessionResponse.action_spec)");
    };
    let shape = format!("{:?}", spec.shape);
    match DType::try_from(spec.dtype) {
        Ok(DType::DtypeFloat32) => {}
        Ok(DType::DtypeInt64) => {
            // Bounds are integers in doubles; shown as integers (a bad value shows as-is).
            let ints = |b: &[f64]| -> Vec<String> {
                b.iter()
                    .map(|x| {
                        if x.fract() == 0.0 && x.abs() < 1e15 {
                            format!("{}", *x as i64)
                        } else {
                            format!("{x}")
                        }
                    })
                    .collect()
            };
            let (lo, hi) = (ints(&spec.minimum), ints(&spec.maximum));
            let kind = if spec.shape.is_empty() {
                let lo0 = spec.minimum.first().copied().unwrap_or(0.0);
                let hi0 = spec.maximum.first().copied().unwrap_or(0.0);
                format!(
                    "Discrete({}): a scalar in [{}, {}]",
                    hi0 - lo0 + 1.0,
                    lo.join(", "),
                    hi.join(", ")
                )
            } else {
                format!(
                    "MultiDiscrete: shape {shape}, element bounds [{}] to [{}]",
                    lo.join(", "),
                    hi.join(", ")
                )
            };
            bail!(
                "task {task} has integer actions (action spec dtype DTYPE_INT64, {kind}); \
                 CP3ER and DrQ-v2 need continuous actions (dtype DTYPE_FLOAT32, a Box action \
                 space): pick a task such as dmc/cheetah_run, metaworld/hammer-v3 or \
                 gym/Hopper-v5"
            );
        }
        Ok(other) => bail!(
            "task {task}: the action spec has dtype {}; CP3ER and DrQ-v2 need continuous \
             actions (DTYPE_FLOAT32)",
            other.as_str_name()
        ),
        Err(_) => bail!(
            "task {task}: the action spec has dtype {} (unknown to this cp3er; a newer \
             server?); CP3ER and DrQ-v2 need continuous actions (DTYPE_FLOAT32)",
            spec.dtype
        ),
    }
    Ok(spec)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn session_with_action(task: &str, spec: Option<TensorSpec>) -> OpenSessionResponse {
        OpenSessionResponse {
            action_spec: spec,
            task: Some(cp3er_proto::TaskInfo {
                name: task.into(),
                ..Default::default()
            }),
            ..Default::default()
        }
    }

    #[test]
    fn integer_actions_are_refused_by_name() {
        let discrete = TensorSpec {
            name: "action".into(),
            shape: vec![],
            dtype: DType::DtypeInt64 as i32,
            minimum: vec![0.0],
            maximum: vec![1.0],
        };
        let e = continuous_action_spec(&session_with_action("gym/CartPole-v1", Some(discrete)))
            .unwrap_err()
            .to_string();
        for needle in [
            "gym/CartPole-v1",
            "DTYPE_INT64",
            "Discrete(2): a scalar in [0, 1]",
            "CP3ER and DrQ-v2 need continuous actions",
        ] {
            assert!(e.contains(needle), "{needle:?} not in {e:?}");
        }
        let multi = TensorSpec {
            shape: vec![2],
            dtype: DType::DtypeInt64 as i32,
            minimum: vec![1.0, -2.0],
            maximum: vec![3.0, 1.0],
            ..Default::default()
        };
        let e = continuous_action_spec(&session_with_action("gym/Multi-v0", Some(multi)))
            .unwrap_err()
            .to_string();
        assert!(e.contains("gym/Multi-v0"), "{e}");
        assert!(
            e.contains("MultiDiscrete: shape [2], element bounds [1, -2] to [3, 1]"),
            "{e}"
        );
        // Unknown or missing dtypes and a missing spec are errors too, never a panic.
        for (dtype, needle) in [(99, "dtype 99"), (0, "DTYPE_INVALID"), (1, "DTYPE_UINT8")] {
            let spec = TensorSpec {
                shape: vec![1],
                dtype,
                ..Default::default()
            };
            let e = continuous_action_spec(&session_with_action("t/x", Some(spec)))
                .unwrap_err()
                .to_string();
            assert!(e.contains(needle) && e.contains("t/x"), "{e}");
        }
        let e = continuous_action_spec(&session_with_action("t/y", None))
            .unwrap_err()
            .to_string();
        assert!(e.contains("no action spec"), "{e}");
        let float = TensorSpec {
            shape: vec![6],
            dtype: DType::DtypeFloat32 as i32,
            minimum: vec![-1.0; 6],
            maximum: vec![1.0; 6],
            ..Default::default()
        };
        let ok = continuous_action_spec(&session_with_action("dmc/cheetah_run", Some(float)));
        assert_eq!(ok.map(|s| s.shape).ok(), Some(vec![6]));
    }
}
