//! Golden values: a tiny network (7×4 Placement grid, embed 2, hidden 4, chains up to order 2)
//! with weights given by a formula; its relabelled targets, TD errors, weighted Huber loss and
//! gradients are checked against `golden_reference.py` next to this file, an independent PyTorch
//! implementation of the dense (flattened-embedding) form with autograd, whose output was:
//!
//! ```text
//! reward 0.0 y -0.675890492311051 delta 0.4299247461894472
//! reward -1.1965697338059818 y -1.1965697338059818 delta -0.32578886025155285
//! reward 0.0 y -0.25635328120813683 delta -0.5978066403233094
//! loss 0.08730045024829627
//! adv.b [-0.149357247, 0.010057857, 0.153366106, 0.010057857, -0.044240286, 0.010057857, 0.010057857]
//! embed [0.0, 0.0, -0.006800254, 0.051100815, 0.005013814, -0.037981579, -0.007148051, -0.024680362, 0.039516414, 0.01445405, -0.025972487, -0.038791136, -0.033732402, -0.001786563, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
//! l1.b [0.052699985, -0.075351654, 0.0, 0.0]
//! value.w [-0.012065384, 0.0, 0.0, -0.005672317]
//! l1.cells[cell 17] [-0.013990356, 0.015117504, 0.0, 0.0, -0.021471136, 0.031577925, -0.0, -0.0]
//! ```

use agent::learner::Item;
use agent::net::{param_count, shapes, Params, NAMES};
use agent::{Chain, Learner, LearnerConfig, Spec};
use sim::{Domain, EnvConfig, Task};

/// A skill transition (no task reward, not terminal, no high-level mask).
fn skill_item<'a>(
    s: &'a [u8],
    s_next: &'a [u8],
    action: u8,
    skill_rewards: [f32; 6],
    chain: Chain,
    weight: f32,
) -> Item<'a> {
    Item {
        s,
        s_next,
        action,
        skill_rewards,
        chain,
        weight,
        steps: 1,
        reward: 0.0,
        terminated: false,
    }
}

fn spec() -> Spec {
    let mut config = EnvConfig::new(Task::parse(Domain::Placement, "red").unwrap());
    if let EnvConfig::Placement(c) = &mut config {
        c.width = 7;
    }
    Spec::new(&config, 2, 2, 4).unwrap()
}

fn params(spec: &Spec, phase: f64) -> Params {
    let flat: Vec<f32> = (0..param_count(spec))
        .map(|i| (0.5 * (1.3 * i as f64 + phase).sin()) as f32)
        .collect();
    Params::from_flat(spec, &flat).unwrap()
}

fn grid(agent: usize, red: usize, blue: usize, dir: u8, carry: u8) -> Vec<u8> {
    let mut g: Vec<u8> = [
        [2u8; 7],
        [2, 2, 2, 1, 1, 1, 2],
        [2, 6, 6, 1, 1, 1, 2],
        [2; 7],
    ]
    .concat();
    g[red] = 4;
    g[blue] = 5;
    g[agent] = 3;
    g.extend([dir, carry]);
    g
}

/// The gradients of `grads` (NAMES order) against a reference's printout: whole parameters, and
/// `l1.cells` of cell 17.
fn check_gradients(
    spec: &Spec,
    grads: &[Vec<f32>],
    reference: &[(&str, Vec<f64>)],
    cell17_want: &[f64],
) {
    let grad = |name: &str| &grads[NAMES.iter().position(|n| *n == name).unwrap()];
    for (name, want) in reference {
        assert_eq!(grad(name).len(), want.len(), "{name}");
        for (i, (g, w)) in grad(name).iter().zip(want).enumerate() {
            close(*g as f64, *w, &format!("d loss / d {name}[{i}]"));
        }
    }
    let per_cell = spec.embed * spec.hidden;
    let cell17 = &grad("l1.cells")[17 * per_cell..18 * per_cell];
    assert_eq!(cell17.len(), cell17_want.len());
    for (i, (g, w)) in cell17.iter().zip(cell17_want).enumerate() {
        close(*g as f64, *w, &format!("d loss / d l1.cells[17][{i}]"));
    }
}

fn close(got: f64, want: f64, what: &str) {
    assert!(
        (got - want).abs() <= 2e-5 + 2e-4 * want.abs(),
        "{what}: got {got}, reference {want}"
    );
}

#[test]
fn loss_gradients_and_relabelled_targets_match_the_reference() {
    let spec = spec();
    let config = LearnerConfig {
        gamma: 0.9,
        rho: 0.0,
        ..Default::default()
    };
    let mut learner =
        Learner::with_weights(params(&spec, 0.0), params(&spec, 0.7), config).unwrap();
    let obs = [
        grid(17, 11, 12, 2, 0),
        grid(16, 11, 12, 2, 0),
        grid(17, 11, 12, 2, 1),
        grid(17, 16, 12, 2, 0),
        grid(18, 11, 12, 3, 0),
        grid(18, 11, 12, 0, 0),
    ];
    let red_blue = Chain::new(&[0, 1]).unwrap();
    let items = [
        skill_item(&obs[0], &obs[1], 2, [0.0; 6], Chain::single(0), 1.0),
        skill_item(
            &obs[2],
            &obs[3],
            4,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            red_blue,
            0.5,
        ),
        skill_item(&obs[4], &obs[5], 0, [0.0; 6], red_blue, 0.8),
    ];
    let (stats, grads) = learner.gradients(&items, &[]).unwrap();
    close(stats.loss, 0.08730045024829627, "loss");
    assert_eq!(
        stats.handovers, 1,
        "the red → blue row whose red succeeded takes ψ̄(s, a, blue)"
    );
    for (got, want) in
        stats
            .td_abs
            .iter()
            .zip([0.4299247461894472, 0.32578886025155285, 0.5978066403233094])
    {
        close(*got as f64, want, "|TD error|");
    }
    let reference: [(&str, Vec<f64>); 4] = [
        (
            "adv.b",
            vec![
                -0.149357247,
                0.010057857,
                0.153366106,
                0.010057857,
                -0.044240286,
                0.010057857,
                0.010057857,
            ],
        ),
        (
            "embed",
            vec![
                0.0,
                0.0,
                -0.006800254,
                0.051100815,
                0.005013814,
                -0.037981579,
                -0.007148051,
                -0.024680362,
                0.039516414,
                0.01445405,
                -0.025972487,
                -0.038791136,
                -0.033732402,
                -0.001786563,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
            ],
        ),
        ("l1.b", vec![0.052699985, -0.075351654, 0.0, 0.0]),
        ("value.w", vec![-0.012065384, 0.0, 0.0, -0.005672317]),
    ];
    check_gradients(
        &spec,
        &grads,
        &reference,
        &[
            -0.013990356,
            0.015117504,
            0.0,
            0.0,
            -0.021471136,
            0.031577925,
            -0.0,
            -0.0,
        ],
    );
    assert_eq!(shapes(&spec)[4], vec![28, 2, 4]);
}

#[test]
fn checkpoints_resume_exactly() {
    let spec = spec();
    let dir = std::env::temp_dir().join(format!("sos-golden-ckpt-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut a = Learner::new(spec, LearnerConfig::default(), 9).unwrap();
    let obs = grid(17, 11, 12, 2, 0);
    let items = [skill_item(
        &obs,
        &obs,
        1,
        [1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        Chain::single(0),
        1.0,
    )];
    for _ in 0..3 {
        a.update(&items, &[]).unwrap();
    }
    a.save_checkpoint(&dir, serde_json::json!({"env_steps": 12}), 2)
        .unwrap();
    let (mut b, meta) = Learner::resume(&dir, &spec, LearnerConfig::default())
        .unwrap()
        .expect("a checkpoint");
    assert_eq!(
        (meta.updates, meta.extra["env_steps"].as_u64()),
        (3, Some(12))
    );
    a.update(&items, &[]).unwrap();
    b.update(&items, &[]).unwrap();
    assert_eq!(
        a.flat_weights(),
        b.flat_weights(),
        "the resumed learner takes exactly the same next step"
    );
    // An incomplete checkpoint (tensors without metadata) is never picked.
    std::fs::write(dir.join("ckpt-9999999999.safetensors"), b"partial").unwrap();
    assert_eq!(
        Learner::resume(&dir, &spec, LearnerConfig::default())
            .unwrap()
            .unwrap()
            .1
            .updates,
        3
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Relabelling every chain (`chains` given) gathers each transition's cells once for all its
/// rows; the gradients must be those of the rows written out one item per chain.
#[test]
fn relabelling_every_chain_gives_the_gradients_of_the_rows_written_out() {
    use agent::relabel::RewardForm;
    let spec = spec();
    let obs = [
        grid(17, 11, 12, 2, 0),
        grid(16, 11, 12, 2, 0),
        grid(17, 11, 12, 2, 1),
        grid(17, 16, 12, 2, 0),
    ];
    let chains = [
        Chain::single(0),
        Chain::single(1),
        Chain::new(&[0, 1]).unwrap(),
    ];
    let items = [
        skill_item(&obs[0], &obs[1], 2, [0.0; 6], chains[0], 1.0),
        skill_item(
            &obs[2],
            &obs[3],
            4,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            chains[2],
            0.5,
        ),
    ];
    let written_out: Vec<Item> = items
        .iter()
        .flat_map(|it| chains.iter().map(move |&chain| Item { chain, ..*it }))
        .collect();
    for form in [RewardForm::Paper, RewardForm::NextState] {
        let config = LearnerConfig {
            form,
            ..Default::default()
        };
        let mut a = Learner::with_weights(params(&spec, 0.0), params(&spec, 0.7), config).unwrap();
        let mut b = Learner::with_weights(params(&spec, 0.0), params(&spec, 0.7), config).unwrap();
        let (sa, ga) = a.gradients(&items, &chains).unwrap();
        let (sb, gb) = b.gradients(&written_out, &[]).unwrap();
        assert_eq!((sa.rows, sa.handovers), (6, 1), "{form:?}");
        assert_eq!((sb.rows, sb.handovers), (6, 1), "{form:?}");
        close(sa.loss, sb.loss, &format!("{form:?} loss"));
        for (name, (x, y)) in NAMES.iter().zip(ga.iter().zip(&gb)) {
            for (i, (x, y)) in x.iter().zip(y).enumerate() {
                close(*x as f64, *y as f64, &format!("{form:?} d/d {name}[{i}]"));
            }
        }
    }
}

/// `update` steps Adam inside the parameters' storage: the result must be Adam's step on the
/// host copy of the same gradients, clipped the same way.
#[test]
fn an_update_is_adams_step_on_the_clipped_gradients() {
    let spec = spec();
    let obs = [grid(17, 11, 12, 2, 0), grid(16, 11, 12, 2, 0)];
    let items = [skill_item(
        &obs[0],
        &obs[1],
        3,
        [1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        Chain::single(0),
        1.0,
    )];
    // A small clip norm, so that the scale is not 1.
    let config = LearnerConfig {
        grad_clip: 0.01,
        ..Default::default()
    };
    let mut learner =
        Learner::with_weights(params(&spec, 0.0), params(&spec, 0.7), config).unwrap();
    let mut adam = learner.adam.clone();
    let mut host: Vec<Vec<f32>> = learner
        .online()
        .tensors
        .iter()
        .map(|t| t.flatten_all().unwrap().to_vec1().unwrap())
        .collect();
    for _ in 0..3 {
        let (stats, grads) = learner.gradients(&items, &[]).unwrap();
        assert!(
            stats.grad_norm > 0.01,
            "the clip must bite: norm {}",
            stats.grad_norm
        );
        adam.step(
            &mut host,
            &grads,
            agent::adam::clip_scale(stats.grad_norm, 0.01),
        );
        let stats_update = learner.update(&items, &[]).unwrap();
        assert_eq!(stats_update.grad_norm, stats.grad_norm);
        assert_eq!(learner.flat_weights(), host.concat());
    }
}

/// The high level's shape (no chain slots, one output per chain: 3 here) and its SMDP target
/// y = R + γ^k(1 − terminated)·Q̄(s', argmax Q(s', ·)), against `golden_reference_high.py`, an
/// independent implementation of the dense form in HIPS autograd, whose output was:
///
/// ```text
/// y -0.260834907473559 delta 0.5600810039311639
/// y 0.59049 delta -0.6251016469865243
/// y 0.10234102661342301 delta 0.6342760772425098
/// loss 0.13848527987114834
/// adv.b [-0.188067057, 0.085256838, 0.102810219]
/// embed [0.0, 0.0, 0.018545117, -0.103908726, 0.021098839, 0.077241041, -0.020023182, 0.042625713, -0.060295917, 0.000516489, 0.060779885, 0.05643629, 0.043851354, -0.020893841, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
/// l1.b [0.013801955, 0.023749541, 0.137765529, 0.014114545]
/// value.w [0.0, 0.004819577, 0.164772374, 0.071838682]
/// l1.cells[cell 17] [0.005709371, 0.008981802, 0.049040268, -0.000766678, -0.002207898, -0.004399605, -0.027702416, -0.006964932]
/// ```
#[test]
fn the_high_levels_smdp_loss_and_gradients_match_the_reference() {
    let low = spec();
    let mut config = EnvConfig::new(Task::parse(Domain::Placement, "both").unwrap());
    if let EnvConfig::Placement(c) = &mut config {
        c.width = 7;
    }
    let spec = Spec::high(&config, 3, 2, 4).unwrap();
    assert_eq!(
        (spec.max_order, spec.actions, spec.extra(), spec.cells),
        (0, 3, 7, low.cells)
    );
    let config = LearnerConfig {
        gamma: 0.9,
        smdp: true,
        ..Default::default()
    };
    let mut learner =
        Learner::with_weights(params(&spec, 0.0), params(&spec, 0.7), config).unwrap();
    let obs = [
        grid(17, 11, 12, 2, 0),
        grid(16, 11, 12, 2, 0),
        grid(17, 11, 12, 2, 1),
        grid(17, 16, 12, 2, 0),
        grid(18, 11, 12, 3, 0),
        grid(18, 11, 12, 0, 0),
    ];
    // (s, s', chain index, R, k, terminated, PER weight), as in the reference.
    let rows = [
        (0, 1, 2u8, 0.0f32, 3u8, false, 1.0f32),
        (2, 3, 0, 0.59049, 5, true, 0.5),
        (4, 5, 1, 0.25, 1, false, 0.8),
    ];
    let items: Vec<Item> = rows
        .iter()
        .map(|&(s, s2, action, reward, steps, terminated, weight)| Item {
            s: &obs[s],
            s_next: &obs[s2],
            action,
            skill_rewards: [0.0; 6],
            reward,
            terminated,
            chain: Chain::single(0),
            weight,
            steps,
        })
        .collect();
    let (stats, grads) = learner.gradients(&items, &[]).unwrap();
    close(stats.loss, 0.13848527987114834, "loss");
    for (got, want) in stats
        .targets
        .iter()
        .zip([-0.260834907473559, 0.59049, 0.10234102661342301])
    {
        close(*got as f64, want, "SMDP target");
    }
    for (got, want) in
        stats
            .td_abs
            .iter()
            .zip([0.5600810039311639, 0.6251016469865243, 0.6342760772425098])
    {
        close(*got as f64, want, "|TD error|");
    }
    let reference: [(&str, Vec<f64>); 4] = [
        ("adv.b", vec![-0.188067057, 0.085256838, 0.102810219]),
        (
            "embed",
            vec![
                0.0,
                0.0,
                0.018545117,
                -0.103908726,
                0.021098839,
                0.077241041,
                -0.020023182,
                0.042625713,
                -0.060295917,
                0.000516489,
                0.060779885,
                0.05643629,
                0.043851354,
                -0.020893841,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
            ],
        ),
        (
            "l1.b",
            vec![0.013801955, 0.023749541, 0.137765529, 0.014114545],
        ),
        ("value.w", vec![0.0, 0.004819577, 0.164772374, 0.071838682]),
    ];
    check_gradients(
        &spec,
        &grads,
        &reference,
        &[
            0.005709371,
            0.008981802,
            0.049040268,
            -0.000766678,
            -0.002207898,
            -0.004399605,
            -0.027702416,
            -0.006964932,
        ],
    );
    // The high level relabels nothing.
    assert!(learner.gradients(&items, &[Chain::single(0)]).is_err());
}
