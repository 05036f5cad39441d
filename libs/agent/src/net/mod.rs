//! The UVFA Q-network ψ(s, a, g1 → … → gn) in candle (paper A.5).
//!
//! Input: the flattened per-cell object embeddings, then the dense inputs of [`Spec::encode`].
//! A 3-layer MLP: input → hidden → hidden → dueling head (value + advantage − mean advantage).
//!
//! The first layer is computed exactly but cheaply: with W1 split per cell as W1_p,
//! the flattened-embedding product is Σ_p W1_p·E[o_p]; the projections P[p, o] = W1_p·E[o] are
//! computed once per forward (cells × objects × embed × hidden, independent of the batch) and a
//! batch gathers and sums its rows. Values and gradients are those of the dense form.
//!
//! Two ways through the same network: [`Params::forward`], a candle graph (autograd works
//! through it), and the host path the learner and the policy take ([`Params::first_layer_host`],
//! [`Params::forward_host`], [`Params::backward_host`] and the first layer's gradient loops),
//! where only the matrix products are candle ops. A unit test holds the two to the same values
//! and gradients.

mod graph;
mod host;
mod kernels;
mod objects;
mod objects_host;
mod policy;
mod rows;

pub use host::{Activations, QRows};
pub(crate) use kernels::{add_sparse_product, projections_into};
pub(crate) use kernels::{first_layer_grads, sparse_product_grad};
pub use objects::{object_width, LOCAL_WIDTH};
pub(crate) use objects_host::ObjectsKept;
pub use policy::Policy;
pub use rows::{argmax, max, q_rows, Rows};

use candle_core::{Device, Tensor, Var};
use sim::Rng;

use crate::spec::{Spec, NUM_OBJECTS};
use crate::{AgentError, Result};

/// Parameter names (the order of every flat vector, checkpoint and weights message): the
/// paper's network's ten, sorted, then the object set encoder's four when the spec has one, its
/// second layer's two when it has two and its local map when it reads the cells around the agent
/// ([`names`]), so a network without them keeps the layout it always had.
pub const NAMES: [&str; 17] = [
    "adv.b", "adv.w", "embed", "l1.b", "l1.cells", "l1.extra", "l2.b", "l2.w", "value.b",
    "value.w", "obj.b", "obj.wd", "obj.wp", "obj.wx", "obj.b2", "obj.w2", "obj.wl",
];
/// Positions in NAMES.
pub const ADV_B: usize = 0;
pub const ADV_W: usize = 1;
pub const EMBED: usize = 2;
pub const L1_B: usize = 3;
pub const L1_CELLS: usize = 4;
pub const L1_EXTRA: usize = 5;
pub const L2_B: usize = 6;
pub const L2_W: usize = 7;
pub const VALUE_B: usize = 8;
pub const VALUE_W: usize = 9;
/// The object set encoder's (`Spec::objects` > 0; `net/objects.rs`): the units' bias, the map
/// of the row's dense inputs into them, the pooled units' map into the first layer, the
/// objects' features' map into the units, then with `Spec::object_layers` = 2 the second
/// layer's bias and weights, then with `Spec::object_local` the map of the cells around the
/// agent into the units.
pub const OBJ_NAMES: std::ops::Range<usize> = VALUE_W + 1..NAMES.len();

/// The object set encoder's parameters in `spec`'s network, as their names.
fn object_names(spec: &Spec) -> Vec<&'static str> {
    if spec.objects == 0 {
        return Vec::new();
    }
    let all = &NAMES[OBJ_NAMES];
    let mut names = all[..4].to_vec();
    if spec.object_layers == 2 {
        names.extend_from_slice(&all[4..6]);
    }
    if spec.object_local {
        names.push(all[6]);
    }
    names
}

/// How many of the object set encoder's parameters `spec`'s network has.
pub fn object_params(spec: &Spec) -> usize {
    object_names(spec).len()
}

/// The names of the parameters of `spec`'s network, in order.
pub fn names(spec: &Spec) -> Vec<&'static str> {
    let mut names = NAMES[..OBJ_NAMES.start].to_vec();
    names.extend(object_names(spec));
    names
}

/// The shapes of the parameters of `spec`'s network, in [`names`] order.
pub fn shapes(spec: &Spec) -> Vec<Vec<usize>> {
    let (h, a) = (spec.hidden, spec.actions);
    let mut shapes = vec![
        vec![a],
        vec![h, a],
        vec![NUM_OBJECTS, spec.embed],
        vec![h],
        vec![spec.cells, spec.embed, h],
        vec![spec.extra(), h],
        vec![h],
        vec![h, h],
        vec![1],
        vec![h, 1],
    ];
    if spec.objects > 0 {
        let u = spec.objects;
        shapes.extend([
            vec![u],
            vec![spec.extra(), u],
            vec![2 * u, h],
            vec![objects::object_width(spec), u],
        ]);
        if spec.object_layers == 2 {
            shapes.extend([vec![u], vec![u, u]]);
        }
        if spec.object_local {
            shapes.push(vec![objects::LOCAL_WIDTH, u]);
        }
    }
    shapes
}

/// Number of parameters of the network of `spec`.
pub fn param_count(spec: &Spec) -> usize {
    shapes(spec)
        .iter()
        .map(|s| s.iter().product::<usize>())
        .sum()
}

/// A full set of parameter values (online, target or a received policy), in NAMES order.
#[derive(Clone, Debug)]
pub struct Params {
    pub spec: Spec,
    pub tensors: Vec<Tensor>,
}

impl Params {
    /// PyTorch's default initialisation from a seeded RNG, in [`names`] order: Linear weights
    /// and biases uniform in ±1/√fan_in, embeddings standard normal.
    pub fn init(spec: &Spec, seed: u64) -> Result<Params> {
        let mut rng = Rng::derived(seed, 0x5_EE_D0_F4_E7);
        let fan_in_1 = spec.input_width() as f64;
        let h = spec.hidden as f64;
        let mut flat = Vec::with_capacity(param_count(spec));
        for (name, shape) in names(spec).iter().zip(shapes(spec)) {
            let n: usize = shape.iter().product();
            match *name {
                "embed" => flat.extend((0..n).map(|_| normal(&mut rng) as f32)),
                _ => {
                    let fan_in = match *name {
                        "l1.b" | "l1.cells" | "l1.extra" => fan_in_1,
                        "obj.b" | "obj.wd" | "obj.wx" | "obj.wl" => {
                            (objects::object_width(spec)
                                + spec.extra()
                                + if spec.object_local {
                                    objects::LOCAL_WIDTH
                                } else {
                                    0
                                }) as f64
                        }
                        "obj.wp" => (2 * spec.objects) as f64,
                        "obj.b2" | "obj.w2" => spec.objects as f64,
                        _ => h,
                    };
                    let bound = 1.0 / fan_in.sqrt();
                    flat.extend((0..n).map(|_| ((rng.unit_f64() * 2.0 - 1.0) * bound) as f32));
                }
            }
        }
        Params::from_flat(spec, &flat)
    }

    /// Builds the tensors from a flat vector in NAMES order; a wrong length is an error.
    pub fn from_flat(spec: &Spec, flat: &[f32]) -> Result<Params> {
        if flat.len() != param_count(spec) {
            return Err(AgentError::Invalid(format!(
                "weights have {} values, the network of this config needs {}",
                flat.len(),
                param_count(spec)
            )));
        }
        if let Some(i) = flat.iter().position(|w| !w.is_finite()) {
            return Err(AgentError::Invalid(format!(
                "weight {i} is {}: non-finite weights are refused",
                flat[i]
            )));
        }
        let mut tensors = Vec::with_capacity(names(spec).len());
        let mut at = 0;
        for shape in shapes(spec) {
            let n: usize = shape.iter().product();
            tensors.push(Tensor::from_slice(&flat[at..at + n], shape, &Device::Cpu)?);
            at += n;
        }
        Ok(Params {
            spec: *spec,
            tensors,
        })
    }

    pub fn to_flat(&self) -> Result<Vec<f32>> {
        let mut flat = Vec::with_capacity(param_count(&self.spec));
        for t in &self.tensors {
            flat.extend(t.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(flat)
    }

    pub fn get(&self, name: &str) -> &Tensor {
        &self.tensors[names(&self.spec)
            .iter()
            .position(|n| *n == name)
            .expect("parameter name")]
    }
}

/// Trainable copies of a parameter set.
pub fn vars(params: &Params) -> Result<Vec<Var>> {
    Ok(params
        .tensors
        .iter()
        .map(Var::from_tensor)
        .collect::<candle_core::Result<Vec<_>>>()?)
}

pub fn params_of(spec: &Spec, vars: &[Var]) -> Params {
    Params {
        spec: *spec,
        tensors: vars.iter().map(|v| v.as_tensor().clone()).collect(),
    }
}

fn normal(rng: &mut Rng) -> f64 {
    // Box–Muller.
    let u1 = rng.unit_f64().max(1e-300);
    let u2 = rng.unit_f64();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Runs `f` on the values of an f32 CPU tensor without copying them (a strided view is made
/// contiguous first).
pub fn with_values<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    if !t.is_contiguous() {
        return with_values(&t.contiguous()?, f);
    }
    let (storage, layout) = t.storage_and_layout();
    let (start, end) = layout.contiguous_offsets().ok_or_else(|| {
        AgentError::Invalid("a contiguous tensor without contiguous offsets".into())
    })?;
    match &*storage {
        candle_core::Storage::Cpu(cpu) => Ok(f(&cpu.as_slice::<f32>()?[start..end])),
        _ => Err(AgentError::Invalid("the learner runs on the CPU".into())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Chain;
    use sim::{Domain, EnvConfig, Task};

    /// A Crafting network with a hidden width that is not a multiple of the 64-lane blocks and
    /// an odd embedding width, so that every tail of the hand-written loops runs.
    fn spec() -> Spec {
        let mut config = EnvConfig::new(Task::parse(Domain::Crafting, "wood").unwrap());
        if let EnvConfig::Crafting(c) = &mut config {
            c.width = 6;
            c.height = 5;
        }
        Spec::new(&config, 2, 3, 70).unwrap()
    }

    fn batch(spec: &Spec, n: usize, rng: &mut Rng) -> Rows {
        let mut rows = Rows::default();
        for _ in 0..n {
            let obs: Vec<u8> = (0..spec.obs_len())
                .map(|i| {
                    if i < spec.cells {
                        rng.below(NUM_OBJECTS) as u8
                    } else {
                        rng.below(3) as u8
                    }
                })
                .collect();
            let chain = Chain::new(&[rng.below(3) as u8, rng.below(3) as u8]).unwrap();
            rows.push(spec, &obs, &chain);
        }
        rows
    }

    fn close(got: &[f32], want: &[f32], what: &str) {
        assert_eq!(got.len(), want.len(), "{what}");
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - w).abs() <= 1e-5 + 1e-4 * w.abs(),
                "{what}[{i}]: by hand {g}, candle {w}"
            );
        }
    }

    /// The high-level shape of the same domain: no chain slots, one output per chain (5, an
    /// odd count).
    fn high_spec() -> Spec {
        let low = spec();
        Spec {
            max_order: 0,
            actions: 5,
            ..low
        }
    }

    #[test]
    fn the_hand_forward_and_backward_match_candle_autograd() {
        // Chains 3 and 4 start with skill 0, chain 2 with skill 1 (the actions 0 and 1 alone).
        let chains = [
            Chain::single(0),
            Chain::single(1),
            Chain::new(&[1, 0]).unwrap(),
            Chain::new(&[0, 1]).unwrap(),
            Chain::new(&[0, 2]).unwrap(),
        ];
        let shared = high_spec().with_shared_first(&chains);
        assert_eq!(
            (0..5).map(|a| shared.parents.of(a)).collect::<Vec<_>>(),
            [None, None, Some(1), Some(0), Some(0)]
        );
        for spec in [spec(), high_spec(), shared] {
            hand_against_candle(spec);
        }
    }

    /// With the object set encoder, in the egocentric view; 5 units.
    #[test]
    fn the_object_encoders_hand_forward_and_backward_match_candle_autograd() {
        let ego = Spec::new(
            &EnvConfig::new(Task::parse(Domain::Crafting, "wood").unwrap()),
            2,
            3,
            70,
        )
        .unwrap()
        .with_view(crate::spec::View::EgocentricSectors);
        let alone = ego
            .with_objects(5)
            .with_positions(false)
            .with_object_local(true);
        for spec in [
            ego.with_objects(5),
            ego.with_objects(5).with_object_layers(2),
            ego.with_objects(5).with_positions(false),
            alone,
            alone.with_object_layers(2),
        ] {
            assert_eq!(
                names(&spec).len(),
                10 + 4 + 2 * (spec.object_layers == 2) as usize + spec.object_local as usize
            );
            hand_against_candle(spec);
        }
    }

    fn hand_against_candle(spec: Spec) {
        let mut rng = Rng::new(11);
        let params = Params::init(&spec, 5).unwrap();
        let rows = batch(&spec, 9, &mut rng);
        let n = rows.n;
        // candle: the graph of `Params::forward` (GatherSum and its backward included).
        let vars = vars(&params).unwrap();
        let (cells, extra) = rows.tensors(&spec).unwrap();
        let q = params_of(&spec, &vars).forward(&cells, &extra).unwrap();
        let a = spec.actions;
        let g: Vec<f32> = (0..n * a)
            .map(|_| (rng.unit_f64() * 2.0 - 1.0) as f32)
            .collect();
        let store = (&q * Tensor::from_slice(&g, (n, a), &Device::Cpu).unwrap())
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        // By hand.
        let pre = params
            .first_layer_host(
                &params.host_projections().unwrap(),
                &rows.cells,
                None,
                &rows.extra,
            )
            .unwrap();
        let act = params.forward_host(pre, n).unwrap();
        close(
            &act.q.values,
            &q.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            "ψ",
        );
        let mut grads: Vec<Vec<f32>> = shapes(&spec)
            .iter()
            .map(|s| vec![0.0; s.iter().product()])
            .collect();
        let d_pre = params.backward_host(&act, &g, &mut grads).unwrap();
        sparse_product_grad(
            &rows.extra,
            spec.extra(),
            &d_pre,
            spec.hidden,
            &mut grads[L1_EXTRA],
        );
        let (low, high) = grads.split_at_mut(L1_CELLS);
        let e = params.tensors[EMBED]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let w1 = params.tensors[L1_CELLS]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let sq = first_layer_grads(
            &d_pre,
            &rows.cells,
            &e,
            &w1,
            spec.cells,
            spec.embed,
            spec.hidden,
            &mut high[0],
            &mut low[EMBED],
        );
        // The object set encoder's host backward, from what its host forward kept.
        if let (_, Some(kept)) = params
            .first_layer_kept(
                &params.host_projections().unwrap(),
                &rows.cells,
                None,
                &rows.extra,
            )
            .unwrap()
        {
            params.object_grads_of(&kept, &d_pre, &mut grads).unwrap();
        }
        let plain: f64 = grads[L1_CELLS]
            .iter()
            .map(|&x| (x as f64) * (x as f64))
            .sum();
        assert!(
            (sq - plain).abs() <= 1e-4 * plain,
            "Σ dW1²: {sq} formed with it, {plain} after"
        );
        if !spec.positions {
            // Without the per-position encodings nothing reads embed and l1.cells: the learner
            // leaves them at zero gradient (`Learner::backprop`), and candle has none.
            for i in [EMBED, L1_CELLS] {
                assert!(
                    store.get(vars[i].as_tensor()).is_none(),
                    "{} is off the graph",
                    names(&spec)[i]
                );
                grads[i].fill(0.0);
            }
        }
        for (i, name) in names(&spec).iter().enumerate() {
            if !spec.positions && (i == EMBED || i == L1_CELLS) {
                continue;
            }
            let want = store
                .get(vars[i].as_tensor())
                .expect("every parameter has a gradient")
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            close(&grads[i], &want, &format!("d/d {name}"));
        }
    }

    #[test]
    fn the_policy_acts_on_the_candle_graphs_values() {
        let spec = spec();
        let mut rng = Rng::new(12);
        let params = Params::init(&spec, 6).unwrap();
        let rows = batch(&spec, 7, &mut rng);
        let (cells, extra) = rows.tensors(&spec).unwrap();
        let graph = params
            .forward(&cells, &extra)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        close(&q_rows(&params, &rows).unwrap().values, &graph, "ψ");
    }

    /// `Policy::values` is the greedy value of the candle graph's ψ row by row, and the policy's
    /// greedy action takes it.
    #[test]
    fn the_policys_values_are_the_graphs_row_maxima() {
        let spec = spec();
        let mut rng = Rng::new(13);
        let params = Params::init(&spec, 7).unwrap();
        let obs: Vec<Vec<u8>> = (0..6)
            .map(|_| {
                (0..spec.obs_len())
                    .map(|i| {
                        if i < spec.cells {
                            rng.below(NUM_OBJECTS) as u8
                        } else {
                            rng.below(3) as u8
                        }
                    })
                    .collect()
            })
            .collect();
        let batch: Vec<(&[u8], Chain)> = obs
            .iter()
            .map(|o| {
                (
                    &o[..],
                    Chain::new(&[rng.below(3) as u8, rng.below(3) as u8]).unwrap(),
                )
            })
            .collect();
        let mut rows = Rows::default();
        for (o, c) in &batch {
            rows.push(&spec, o, c);
        }
        let (cells, extra) = rows.tensors(&spec).unwrap();
        let graph = params
            .forward(&cells, &extra)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let mut policy = Policy::new(params, 0);
        let values = policy.values(&batch).unwrap();
        let maxima: Vec<f32> = graph.iter().map(|row| max(row)).collect();
        close(&values, &maxima, "max ψ");
        let mut actions = Vec::new();
        policy.act(&batch, 0.0, &mut rng, &mut actions).unwrap();
        for (j, &a) in actions.iter().enumerate() {
            assert!(
                (graph[j][a as usize] - maxima[j]).abs() <= 1e-5,
                "row {j}: greedy action {a} of {:?}",
                graph[j]
            );
        }
        assert!(policy.values(&[]).unwrap().is_empty());
    }
}
