//! `matmul::onednn_fp32_matmul`: float32 products on oneDNN only where they keep float32's
//! accuracy, and an update's numbers the same as on libtorch's default kernels to float32's
//! rounding. The setting is process-wide, so the test that switches it is this binary's only one
//! that builds tensors.
use cp3er_agent::matmul::{fp32_accurate, onednn_fp32_matmul, use_default_kernels, MatmulKernels};
use cp3er_agent::{Agent, Batch, Config, ObsSpec, UpdateMetrics};
use tch::{Device, Kind, Tensor};

#[test]
fn the_accuracy_rule_takes_float32_errors_and_refuses_bfloat16_ones() {
    // What this AMD EPYC's check gave: oneDNN 1.48e-6, MKL 1.24e-6.
    assert!(fp32_accurate(1.48e-6, 1.24e-6));
    // Below the floor of 1e-6 of the result's scale, whatever the default's error.
    assert!(fp32_accurate(9e-7, 0.0));
    // bfloat16 inputs: 2^-9 relative per entry, about 1e-3 on the result.
    assert!(!fp32_accurate(1.2e-3, 1.24e-6));
    // More than 4x the default's error is not float32's accuracy either.
    assert!(!fp32_accurate(5.1e-6, 1.24e-6));
}

fn updates(agent: &mut Agent, batch: &Batch, n: usize) -> UpdateMetrics {
    let mut last = agent.update(batch);
    for _ in 1..n {
        last = agent.update(batch);
    }
    last
}

#[test]
fn products_keep_float32_accuracy_and_an_update_its_numbers_on_either_kernel() {
    // Hidden 256 and batch 256 (the dmc-states preset's products) on 15-dimensional states.
    let cfg = Config::preset("dmc-states").unwrap();
    let (dim, act, b) = (15i64, 6usize, cfg.method.batch_size as i64);
    let batch = {
        let _init = cp3er_agent::init_lock();
        tch::manual_seed(3);
        Batch {
            obs: Tensor::randn([b, dim], (Kind::Float, Device::Cpu)),
            next_obs: Tensor::randn([b, dim], (Kind::Float, Device::Cpu)),
            action: Tensor::rand([b, act as i64], (Kind::Float, Device::Cpu)) * 2.0 - 1.0,
            reward: Tensor::rand([b, 1], (Kind::Float, Device::Cpu)),
            discount: Tensor::full([b, 1], 0.99, (Kind::Float, Device::Cpu)),
        }
    };
    let new_agent =
        || Agent::new(&cfg, ObsSpec::state(dim as usize), act, Device::Cpu, 11).unwrap();
    let (mut on_default, mut on_chosen) = (new_agent(), new_agent());

    let default = updates(&mut on_default, &batch, 3);
    let kernels = onednn_fp32_matmul();
    eprintln!("kernels: {kernels:?}");
    // Whichever kernels were chosen, the products are float32's: 1e-5 of the result's scale.
    let err = cp3er_agent::matmul::product_error();
    assert!(
        err < 1e-5,
        "float32 products with {kernels:?}: error {err:.2e}"
    );
    let chosen = updates(&mut on_chosen, &batch, 3);
    use_default_kernels().unwrap();
    for (name, a, c) in [
        ("critic_loss", default.critic_loss, chosen.critic_loss),
        ("mean_q", default.mean_q, chosen.mean_q),
        ("actor_q", default.actor_q, chosen.actor_q),
        (
            "consistency_loss",
            default.consistency_loss,
            chosen.consistency_loss,
        ),
    ] {
        // Three updates of float32 rounding differences, through Adam's normalized steps.
        let tol = 1e-4 * a.abs().max(1.0);
        eprintln!("{name}: {a} on MKL, {c} on the chosen kernels");
        assert!(
            (a - c).abs() <= tol,
            "{name} after 3 updates: {a} on MKL, {c} on {kernels:?}"
        );
    }
    // The switch took effect where it was made, and nothing switched where it was not: oneDNN's
    // rounding differs from MKL's somewhere in three updates, the default's is MKL's to the bit.
    let same = [
        default.critic_loss == chosen.critic_loss,
        default.mean_q == chosen.mean_q,
        default.actor_q == chosen.actor_q,
        default.consistency_loss == chosen.consistency_loss,
    ];
    match &kernels {
        MatmulKernels::OneDnn { .. } => assert!(
            same.contains(&false),
            "on oneDNN the updates gave MKL's numbers to the bit: the products did not move"
        ),
        MatmulKernels::Default(_) => assert!(!same.contains(&false), "{kernels:?}: {same:?}"),
    }
    // The user's override keeps libtorch's default.
    std::env::set_var(cp3er_agent::matmul::ENV, "mkl");
    assert_eq!(
        onednn_fp32_matmul(),
        MatmulKernels::Default("CP3ER_MATMUL=mkl".into())
    );
    std::env::remove_var(cp3er_agent::matmul::ENV);
}
