//! The UVFA Q-network ψ(s, a, g1 → … → gn) in candle (paper A.5, DESIGN.md).
//!
//! Input: the flattened per-cell object embeddings, then the dense inputs of [`Spec::encode`].
//! A 3-layer MLP: input → hidden → hidden → dueling head (value + advantage − mean advantage).
//!
//! The first layer is computed exactly but cheaply (NOTES.md): with W1 split per cell as W1_p,
//! the flattened-embedding product is Σ_p W1_p·E[o_p]; the projections P[p, o] = W1_p·E[o] are
//! computed once per forward (cells × objects × embed × hidden, independent of the batch) and a
//! batch gathers and sums its rows. Values and gradients are those of the dense form.
//!
//! Two ways through the same network: [`Params::forward`], a candle graph (autograd works
//! through it), and the host path the learner and the policy take ([`Params::first_layer_host`],
//! [`Params::forward_host`], [`Params::backward_host`] and the first layer's gradient loops),
//! where only the matrix products are candle ops. A unit test holds the two to the same values
//! and gradients.

use candle_core::{CpuStorage, CustomOp2, Device, Layout, Shape, Tensor, Var};
use sim::Rng;

use crate::spec::{Spec, NUM_OBJECTS};
use crate::{AgentError, Result};

/// Parameter names, sorted (the order of every flat vector, checkpoint and weights message).
pub const NAMES: [&str; 10] = ["adv.b", "adv.w", "embed", "l1.b", "l1.cells", "l1.extra", "l2.b", "l2.w", "value.b", "value.w"];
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

pub fn shapes(spec: &Spec) -> [Vec<usize>; 10] {
    let (h, a) = (spec.hidden, spec.actions);
    [vec![a], vec![h, a], vec![NUM_OBJECTS, spec.embed], vec![h], vec![spec.cells, spec.embed, h], vec![spec.extra(), h], vec![h], vec![h, h], vec![1], vec![h, 1]]
}

/// Number of parameters of the network of `spec`.
pub fn param_count(spec: &Spec) -> usize {
    shapes(spec).iter().map(|s| s.iter().product::<usize>()).sum()
}

/// A full set of parameter values (online, target or a received policy), in NAMES order.
#[derive(Clone, Debug)]
pub struct Params {
    pub spec: Spec,
    pub tensors: Vec<Tensor>,
}

impl Params {
    /// PyTorch's default initialisation from a seeded RNG, in sorted-name order: Linear weights
    /// and biases uniform in ±1/√fan_in, embeddings standard normal.
    pub fn init(spec: &Spec, seed: u64) -> Result<Params> {
        let mut rng = Rng::derived(seed, 0x5_EE_D0_F4_E7);
        let fan_in_1 = spec.input_width() as f64;
        let h = spec.hidden as f64;
        let mut flat = Vec::with_capacity(param_count(spec));
        for (name, shape) in NAMES.iter().zip(shapes(spec)) {
            let n: usize = shape.iter().product();
            match *name {
                "embed" => flat.extend((0..n).map(|_| normal(&mut rng) as f32)),
                _ => {
                    let fan_in = match *name {
                        "l1.b" | "l1.cells" | "l1.extra" => fan_in_1,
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
            return Err(AgentError::Invalid(format!("weights have {} values, the network of this config needs {}", flat.len(), param_count(spec))));
        }
        if let Some(i) = flat.iter().position(|w| !w.is_finite()) {
            return Err(AgentError::Invalid(format!("weight {i} is {}: non-finite weights are refused", flat[i])));
        }
        let mut tensors = Vec::with_capacity(NAMES.len());
        let mut at = 0;
        for shape in shapes(spec) {
            let n: usize = shape.iter().product();
            tensors.push(Tensor::from_slice(&flat[at..at + n], shape, &Device::Cpu)?);
            at += n;
        }
        Ok(Params { spec: *spec, tensors })
    }

    pub fn to_flat(&self) -> Result<Vec<f32>> {
        let mut flat = Vec::with_capacity(param_count(&self.spec));
        for t in &self.tensors {
            flat.extend(t.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(flat)
    }

    pub fn get(&self, name: &str) -> &Tensor {
        &self.tensors[NAMES.iter().position(|n| *n == name).expect("parameter name")]
    }

    /// ψ(s, ·, chain) for a batch: `cells` holds `rows × spec.cells` gather indices and `extra`
    /// `rows × spec.extra()` dense inputs (both from [`Spec::encode`]). Returns [rows, 7].
    pub fn forward(&self, cells: &Tensor, extra: &Tensor) -> Result<Tensor> {
        let gathered = self.projections()?.apply_op2(&cells.reshape((extra.dim(0)?, self.spec.cells))?, GatherSum)?;
        let h1 = (gathered + extra.matmul(self.get("l1.extra"))?)?.broadcast_add(self.get("l1.b"))?.relu()?;
        let h2 = h1.matmul(self.get("l2.w"))?.broadcast_add(self.get("l2.b"))?.relu()?;
        let value = h2.matmul(self.get("value.w"))?.broadcast_add(self.get("value.b"))?;
        let adv = h2.matmul(self.get("adv.w"))?.broadcast_add(self.get("adv.b"))?;
        let q = adv.broadcast_sub(&adv.mean_keepdim(1)?)?.broadcast_add(&value)?;
        Ok(q)
    }

    /// ψ(s, ·, c) from the first layer's product `pre` ([rows, hidden], before its bias), with
    /// the activations its backward needs ([`Params::backward_host`]): the same operations as
    /// [`Params::forward`] from its first layer on, the matrix products in candle and the bias, ReLU and
    /// dueling arithmetic on the host, without a graph of a dozen small tensor ops.
    pub fn forward_host(&self, mut pre: Vec<f32>, rows: usize) -> Result<Activations> {
        let h = self.spec.hidden;
        with_values(&self.tensors[L1_B], |b| bias_relu(&mut pre, b))?;
        let h1 = Tensor::from_vec(pre, (rows, h), &Device::Cpu)?;
        let mut h2 = with_values(&h1.matmul(&self.tensors[L2_W])?, <[f32]>::to_vec)?;
        with_values(&self.tensors[L2_B], |b| bias_relu(&mut h2, b))?;
        let h2 = Tensor::from_vec(h2, (rows, h), &Device::Cpu)?;
        // One product for both heads: [value.w | adv.w], [hidden, 1 + actions].
        let heads = Tensor::cat(&[&self.tensors[VALUE_W], &self.tensors[ADV_W]], 1)?;
        let (vb, ab) = (with_values(&self.tensors[VALUE_B], |b| b[0])?, with_values(&self.tensors[ADV_B], <[f32]>::to_vec)?);
        let n = self.spec.actions;
        let mut q = QRows { actions: n, values: Vec::with_capacity(rows * n) };
        with_values(&h2.matmul(&heads)?, |o| {
            for r in o.chunks_exact(1 + n) {
                let at = q.values.len();
                q.values.extend(r[1..].iter().zip(&ab).map(|(&x, &b)| x + b));
                let adv = &mut q.values[at..];
                let mean = adv.iter().sum::<f32>() / n as f32;
                for a in adv.iter_mut() {
                    *a += r[0] + vb - mean;
                }
            }
        })?;
        Ok(Activations { h1, h2, heads, q })
    }

    /// ψ(s, ·, c) without gradients from the first layer's product, as host rows.
    pub fn q_from_first_layer(&self, pre: Vec<f32>, rows: usize) -> Result<QRows> {
        Ok(self.forward_host(pre, rows)?.q)
    }

    /// The backward pass of [`Params::forward_host`] for the loss gradient `g` = dL/dψ
    /// ([rows, actions]), derived by hand: the gradients of `l1.b`, `l2.*`, `value.*` and
    /// `adv.*` go into `grads` (NAMES order; the others are left alone), and dL/d`pre` is
    /// returned. ReLU passes the gradient where its output is positive, as PyTorch's does.
    pub fn backward_host(&self, act: &Activations, g: &[f32], grads: &mut [Vec<f32>]) -> Result<Vec<f32>> {
        let (rows, h, n) = (act.q.len(), self.spec.hidden, self.spec.actions);
        let k = 1 + n;
        // ψ = v + a − mean(a): dv = Σ_a g, da = g − mean(g).
        let mut d_out = vec![0f32; rows * k];
        let (mut d_vb, mut d_ab) = (0f32, vec![0f32; n]);
        for (gj, dj) in g.chunks_exact(n).zip(d_out.chunks_exact_mut(k)) {
            let dv: f32 = gj.iter().sum();
            let mean = dv / n as f32;
            dj[0] = dv;
            d_vb += dv;
            for (a, &ga) in gj.iter().enumerate() {
                dj[1 + a] = ga - mean;
                d_ab[a] += ga - mean;
            }
        }
        set(&mut grads[VALUE_B], &[d_vb]);
        set(&mut grads[ADV_B], &d_ab);
        let d_out = Tensor::from_vec(d_out, (rows, k), &Device::Cpu)?;
        with_values(&act.h2.t()?.matmul(&d_out)?, |dh| {
            set(&mut grads[VALUE_W], &dh.chunks_exact(k).map(|r| r[0]).collect::<Vec<_>>());
            grads[ADV_W].clear();
            grads[ADV_W].extend(dh.chunks_exact(k).flat_map(|r| r[1..].iter().copied()));
        })?;
        let mut dz2 = with_values(&d_out.matmul(&act.heads.t()?)?, <[f32]>::to_vec)?;
        with_values(&act.h2, |y| relu_grad(&mut dz2, y))?;
        set(&mut grads[L2_B], &column_sums(&dz2, h));
        let dz2 = Tensor::from_vec(dz2, (rows, h), &Device::Cpu)?;
        with_values(&act.h1.t()?.matmul(&dz2)?, |d| set(&mut grads[L2_W], d))?;
        let mut d_pre = with_values(&dz2.matmul(&self.tensors[L2_W].t()?)?, <[f32]>::to_vec)?;
        with_values(&act.h1, |y| relu_grad(&mut d_pre, y))?;
        set(&mut grads[L1_B], &column_sums(&d_pre, h));
        Ok(d_pre)
    }

    /// The first-layer projections of every (cell, object) pair as a host table (what
    /// [`Params::projections`] computes, by hand).
    pub fn host_projections(&self) -> Result<Vec<f32>> {
        let s = &self.spec;
        let mut out = vec![0f32; s.cells * NUM_OBJECTS * s.hidden];
        self.host_projections_into(None, &mut out)?;
        Ok(out)
    }

    /// The projections of the (cell, object) pairs `want` marks (all without it) into `out`, a
    /// table of [`Params::host_projections`]'s shape; other rows are left as they were.
    pub fn host_projections_into(&self, want: Option<&[bool]>, out: &mut [f32]) -> Result<()> {
        let s = &self.spec;
        with_values(&self.tensors[EMBED], |e| with_values(&self.tensors[L1_CELLS], |w1| projections_into(e, w1, want, s.cells, s.embed, s.hidden, out)))?
    }

    /// The first layer's product (before its bias) from host projections: the gathered cell
    /// sums plus the dense inputs' part, [rows, hidden]. `idx` holds the gather indices of
    /// `cells` per group of rows that share their cells (the rows of one transition, one per
    /// chain it is relabelled for), `group[j]` is row j's group (None: a group per row), and
    /// `extra` the rows' dense inputs; each group is gathered once.
    pub fn first_layer_host(&self, proj: &[f32], idx: &[u32], group: Option<&[usize]>, extra: &[f32]) -> Result<Vec<f32>> {
        let s = &self.spec;
        let (rows_p, h) = (s.cells * NUM_OBJECTS, s.hidden);
        let mut pre = vec![0f32; (idx.len() / s.cells) * h];
        gather_sum(proj, idx, rows_p, h, s.cells, &mut pre);
        if let Some(group) = group {
            pre = group.iter().flat_map(|&g| pre[g * h..(g + 1) * h].iter().copied()).collect();
        }
        with_values(&self.tensors[L1_EXTRA], |w| add_sparse_product(extra, s.extra(), w, h, &mut pre))?;
        Ok(pre)
    }

    /// P[p·NUM_OBJECTS + o] = W1_p · E[o]: [cells × objects, hidden].
    fn projections(&self) -> Result<Tensor> {
        let s = &self.spec;
        let emb = self.get("embed").unsqueeze(0)?.broadcast_as((s.cells, NUM_OBJECTS, s.embed))?.contiguous()?;
        Ok(emb.matmul(self.get("l1.cells"))?.reshape((s.cells * NUM_OBJECTS, s.hidden))?)
    }
}

/// Trainable copies of a parameter set.
pub fn vars(params: &Params) -> Result<Vec<Var>> {
    Ok(params.tensors.iter().map(Var::from_tensor).collect::<candle_core::Result<Vec<_>>>()?)
}

pub fn params_of(spec: &Spec, vars: &[Var]) -> Params {
    Params { spec: *spec, tensors: vars.iter().map(|v| v.as_tensor().clone()).collect() }
}

/// Encoded rows ready for [`Params::forward`].
#[derive(Default)]
pub struct Rows {
    pub cells: Vec<u32>,
    pub extra: Vec<f32>,
    pub n: usize,
}

impl Rows {
    pub fn clear(&mut self) {
        self.cells.clear();
        self.extra.clear();
        self.n = 0;
    }

    pub fn push(&mut self, spec: &Spec, obs: &[u8], chain: &crate::Chain) {
        spec.encode(obs, chain, &mut self.cells, &mut self.extra);
        self.n += 1;
    }

    /// Appends a row of the same observation as `row`'s (one of these rows) under `chain`: its
    /// dense inputs with the chain slots rewritten, and no cells (the learner gathers the
    /// cells once per observation).
    pub fn push_like(&mut self, spec: &Spec, row: usize, chain: &crate::Chain) {
        let e = spec.extra();
        self.extra.extend_from_within(row * e..(row + 1) * e);
        let at = self.extra.len() - e;
        spec.set_chain(&mut self.extra[at..], chain);
        self.n += 1;
    }

    /// Appends the dense inputs of another set's row `row` under `chain` (no cells).
    pub fn push_from(&mut self, spec: &Spec, other: &Rows, row: usize, chain: &crate::Chain) {
        let e = spec.extra();
        self.extra.extend_from_slice(&other.extra[row * e..(row + 1) * e]);
        let at = self.extra.len() - e;
        spec.set_chain(&mut self.extra[at..], chain);
        self.n += 1;
    }

    pub fn tensors(&self, spec: &Spec) -> Result<(Tensor, Tensor)> {
        let cells = Tensor::from_slice(&self.cells, self.cells.len(), &Device::Cpu)?;
        let extra = Tensor::from_slice(&self.extra, (self.n, spec.extra()), &Device::Cpu)?;
        Ok((cells, extra))
    }
}

/// Q values of a batch as host rows.
pub fn q_rows(params: &Params, rows: &Rows) -> Result<QRows> {
    if rows.n == 0 {
        return Ok(QRows { actions: params.spec.actions, values: Vec::new() });
    }
    params.q_from_first_layer(params.first_layer_host(&params.host_projections()?, &rows.cells, None, &rows.extra)?, rows.n)
}

pub fn argmax(q: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in q.iter().enumerate() {
        if v > q[best] {
            best = i;
        }
    }
    best
}

/// The acting side: greedy or ε-greedy actions for a batch of K environments in one forward.
pub struct Policy {
    pub params: Params,
    pub version: u64,
    rows: Rows,
    /// The first layer's projections of these weights, computed at the first forward.
    proj: Option<Vec<f32>>,
}

impl Policy {
    pub fn new(params: Params, version: u64) -> Policy {
        Policy { params, version, rows: Rows::default(), proj: None }
    }

    /// One action per (observation, chain); with probability `epsilon` a uniform one.
    pub fn act(&mut self, batch: &[(&[u8], crate::Chain)], epsilon: f64, rng: &mut Rng, out: &mut Vec<u8>) -> Result<()> {
        out.clear();
        self.rows.clear();
        for (obs, chain) in batch {
            self.rows.push(&self.params.spec, obs, chain);
        }
        if self.rows.n == 0 {
            return Ok(());
        }
        if self.proj.is_none() {
            self.proj = Some(self.params.host_projections()?);
        }
        let pre = self.params.first_layer_host(self.proj.as_deref().expect("just computed"), &self.rows.cells, None, &self.rows.extra)?;
        let q = self.params.q_from_first_layer(pre, self.rows.n)?;
        for row in q.rows() {
            let greedy = argmax(row) as u8;
            out.push(if epsilon > 0.0 && rng.chance(epsilon) { rng.below(q.actions) as u8 } else { greedy });
        }
        Ok(())
    }
}

fn normal(rng: &mut Rng) -> f64 {
    // Box–Muller.
    let u1 = rng.unit_f64().max(1e-300);
    let u2 = rng.unit_f64();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// out[b] = Σ_p table[idx[b, p]]: the first layer's gather-and-sum over cells, with its
/// backward (grad_table[r] = Σ over (b, p) with idx[b, p] = r of grad_out[b]). candle's
/// index_select followed by a sum costs ~30× more on this CPU.
struct GatherSum;

fn contiguous<'a, T: candle_core::WithDType>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<&'a [T]> {
    let (start, end) = l.contiguous_offsets().ok_or_else(|| candle_core::Error::Msg("gather-sum needs contiguous inputs".into()))?;
    Ok(&s.as_slice::<T>()?[start..end])
}

impl CustomOp2 for GatherSum {
    fn name(&self) -> &'static str {
        "gather-sum"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let table = contiguous::<f32>(s1, l1)?;
        let idx = contiguous::<u32>(s2, l2)?;
        let (rows_t, h) = l1.shape().dims2()?;
        let (b, cells) = l2.shape().dims2()?;
        let mut out = vec![0f32; b * h];
        gather_sum(table, idx, rows_t, h, cells, &mut out);
        Ok((CpuStorage::F32(out), Shape::from((b, h))))
    }

    fn bwd(&self, table: &Tensor, idx: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (rows_t, h) = table.dims2()?;
        let (_, cells) = idx.dims2()?;
        let idx = idx.flatten_all()?.to_vec1::<u32>()?;
        let g = grad.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let mut gt = vec![0f32; rows_t * h];
        scatter_sum(&g, &idx, rows_t, h, cells, &mut gt);
        Ok((Some(Tensor::from_vec(gt, (rows_t, h), table.device())?), None))
    }
}

// The two loops below are most of the first layer's time. They are compiled for AVX2 + FMA
// and AVX-512 as well as the x86_64 baseline, and the best the CPU has is chosen at run time
// (multiversion's dispatch is the only unsafe code, generated by the macro).

/// out[b] = Σ_p table[idx[b, p]] (rows of width `h`). The row is summed in blocks of 64 lanes
/// held in registers across the cells, so each table value is loaded once and `out` written once.
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn gather_sum(table: &[f32], idx: &[u32], rows_t: usize, h: usize, cells: usize, out: &mut [f32]) {
    const B: usize = 64;
    for (i, o) in out.chunks_exact_mut(h).enumerate() {
        let idx = &idx[i * cells..(i + 1) * cells];
        let mut at = 0;
        while at + B <= h {
            let mut acc = [0f32; B];
            for &r in idx {
                let r = (r as usize).min(rows_t - 1);
                let row: &[f32; B] = table[r * h + at..r * h + at + B].try_into().expect("block");
                for (a, &v) in acc.iter_mut().zip(row) {
                    *a += v;
                }
            }
            o[at..at + B].copy_from_slice(&acc);
            at += B;
        }
        if at < h {
            let tail = &mut o[at..];
            tail.fill(0.0);
            for &r in idx {
                let r = (r as usize).min(rows_t - 1);
                for (a, &v) in tail.iter_mut().zip(&table[r * h + at..(r + 1) * h]) {
                    *a += v;
                }
            }
        }
    }
}

/// grad_table[idx[b, p]] += grad[b]: the gather's backward.
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
fn scatter_sum(grad: &[f32], idx: &[u32], rows_t: usize, h: usize, cells: usize, gt: &mut [f32]) {
    for (i, gi) in grad.chunks_exact(h).enumerate() {
        for &r in &idx[i * cells..(i + 1) * cells] {
            let r = (r as usize).min(rows_t - 1);
            for (acc, &v) in gt[r * h..(r + 1) * h].iter_mut().zip(gi) {
                *acc += v;
            }
        }
    }
}

// The first layer by hand, for the learner. With W1 split per cell (W1[p, k] the row of cell
// p's embedding component k) and E the embedding table:
//   projections  P[p, o]  = Σ_k E[o, k]·W1[p, k]
//   gradients    dP[p, o] = Σ over rows b holding o in cell p of d[b],
//                dW1[p, k] = Σ_o E[o, k]·dP[p, o],   dE[o, k] = Σ_p ⟨dP[p, o], W1[p, k]⟩.
// Only the pairs (p, o) that some row of the batch holds matter: P elsewhere is never read and
// dP elsewhere is 0. The loops run over blocks of 64 lanes (four independent vector
// accumulators at AVX-512) held in registers, so each value is loaded once per block; with FMA
// the multiply-adds are fused.

const BLOCK: usize = 64;

/// P[p·NUM_OBJECTS + o] = W1_p·E[o] for the pairs `want` marks, or every pair; other rows of
/// `out` are left as they were.
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn projections_into(e: &[f32], w1: &[f32], want: Option<&[bool]>, cells: usize, embed: usize, h: usize, out: &mut [f32]) {
    let fused = multiversion::target::target_cfg_f!(target_feature = "fma");
    for p in 0..cells {
        let w1p = &w1[p * embed * h..(p + 1) * embed * h];
        for o in 0..NUM_OBJECTS {
            if want.is_some_and(|m| !m[p * NUM_OBJECTS + o]) {
                continue;
            }
            let eo = &e[o * embed..(o + 1) * embed];
            let out = &mut out[(p * NUM_OBJECTS + o) * h..(p * NUM_OBJECTS + o + 1) * h];
            blocks(h, |at, n| {
                let mut acc = [0f32; BLOCK];
                for (k, &ek) in eo.iter().enumerate() {
                    for (a, &w) in acc[..n].iter_mut().zip(&w1p[k * h + at..k * h + at + n]) {
                        *a = madd(fused, ek, w, *a);
                    }
                }
                out[at..at + n].copy_from_slice(&acc[..n]);
            });
        }
    }
}

/// The gradients of `l1.cells` and `embed` from the gradient `d_rows` of the gathered sums of
/// the rows whose gather indices are `idx` (one row of `cells` per row of `d_rows`). `d_w1` is
/// written whole and `d_e` added to. Returns Σ dW1² (for the gradient norm).
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn first_layer_grads(d_rows: &[f32], idx: &[u32], e: &[f32], w1: &[f32], cells: usize, embed: usize, h: usize, d_w1: &mut [f32], d_e: &mut [f32]) -> f64 {
    let fused = multiversion::target::target_cfg_f!(target_feature = "fma");
    let rows = d_rows.len() / h;
    let mut dp = vec![0f32; NUM_OBJECTS * h];
    let mut sq = 0f64;
    // dE's sums stay in lanes until the end (a horizontal sum per (p, o, k) would cost more
    // than the products).
    let mut de_lanes = vec![[0f32; BLOCK]; NUM_OBJECTS * embed];
    let full = h / BLOCK * BLOCK;
    for p in 0..cells {
        // dP[p, ·] for this cell, in a buffer that stays in the L1 cache.
        let mut objs = [0usize; NUM_OBJECTS];
        let mut n_objs = 0;
        let mut seen = [false; NUM_OBJECTS];
        for b in 0..rows {
            let o = idx[b * cells + p] as usize % NUM_OBJECTS;
            let (row, d) = (&mut dp[o * h..(o + 1) * h], &d_rows[b * h..(b + 1) * h]);
            if std::mem::replace(&mut seen[o], true) {
                for (a, &x) in row.iter_mut().zip(d) {
                    *a += x;
                }
            } else {
                row.copy_from_slice(d);
                objs[n_objs] = o;
                n_objs += 1;
            }
        }
        let objs = &objs[..n_objs];
        let w1p = &w1[p * embed * h..(p + 1) * embed * h];
        let mut sq_p = [0f32; BLOCK];
        let mut sq_tail = 0f32;
        for (k, dw) in d_w1[p * embed * h..(p + 1) * embed * h].chunks_exact_mut(h).enumerate() {
            for at in (0..full).step_by(BLOCK) {
                let mut acc = [0f32; BLOCK];
                for &o in objs {
                    let ek = e[o * embed + k];
                    for (a, &d) in acc.iter_mut().zip(block(&dp, o * h + at)) {
                        *a = madd(fused, ek, d, *a);
                    }
                }
                for (q, &a) in sq_p.iter_mut().zip(&acc) {
                    *q = madd(fused, a, a, *q);
                }
                dw[at..at + BLOCK].copy_from_slice(&acc);
            }
            for x in full..h {
                let v: f32 = objs.iter().map(|&o| e[o * embed + k] * dp[o * h + x]).sum();
                dw[x] = v;
                sq_tail += v * v;
            }
        }
        sq += (hsum(sq_p) + sq_tail) as f64;
        for &o in objs {
            let d = &dp[o * h..(o + 1) * h];
            for k in 0..embed {
                let w = &w1p[k * h..(k + 1) * h];
                let mut acc = de_lanes[o * embed + k];
                for (wb, db) in w[..full].chunks_exact(BLOCK).zip(d[..full].chunks_exact(BLOCK)) {
                    for ((a, &w), &d) in acc.iter_mut().zip(wb).zip(db) {
                        *a = madd(fused, w, d, *a);
                    }
                }
                de_lanes[o * embed + k] = acc;
                d_e[o * embed + k] += (full..h).map(|x| w[x] * d[x]).sum::<f32>();
            }
        }
    }
    for (de, lanes) in d_e.iter_mut().zip(de_lanes) {
        *de += hsum(lanes);
    }
    sq
}

#[inline(always)]
fn block(x: &[f32], at: usize) -> &[f32; BLOCK] {
    x[at..at + BLOCK].try_into().expect("a block")
}

/// a·b + c, fused into one instruction where the CPU has FMA (`fused` is a constant of each
/// compiled version; without FMA, `mul_add` would be a library call).
#[inline(always)]
fn madd(fused: bool, a: f32, b: f32, c: f32) -> f32 {
    if fused {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// The sum of a block's lanes by halves (vector adds; a running sum would be 64 dependent ones).
#[inline(always)]
fn hsum(acc: [f32; BLOCK]) -> f32 {
    let mut x = acc;
    let mut n = BLOCK / 2;
    while n > 0 {
        for i in 0..n {
            x[i] += x[i + n];
        }
        n /= 2;
    }
    x[0]
}

/// Calls `f(at, n)` for the blocks of a row of `h`: full blocks of BLOCK, then the rest.
#[inline(always)]
fn blocks(h: usize, mut f: impl FnMut(usize, usize)) {
    let mut at = 0;
    while at + BLOCK <= h {
        f(at, BLOCK);
        at += BLOCK;
    }
    if at < h {
        f(at, h - at);
    }
}

/// The activations of [`Params::forward_host`]: the two hidden layers, the heads' weights and ψ.
pub struct Activations {
    pub h1: Tensor,
    pub h2: Tensor,
    pub heads: Tensor,
    pub q: QRows,
}

/// ψ of a batch: `actions` values per row, rows one after another.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct QRows {
    pub actions: usize,
    pub values: Vec<f32>,
}

impl QRows {
    pub fn len(&self) -> usize {
        self.values.len() / self.actions.max(1)
    }

    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    pub fn row(&self, j: usize) -> &[f32] {
        &self.values[j * self.actions..(j + 1) * self.actions]
    }

    pub fn rows(&self) -> std::slice::ChunksExact<'_, f32> {
        self.values.chunks_exact(self.actions.max(1))
    }
}

fn set(v: &mut Vec<f32>, x: &[f32]) {
    v.clear();
    v.extend_from_slice(x);
}

/// d ← d where the ReLU's output y is positive, else 0.
fn relu_grad(d: &mut [f32], y: &[f32]) {
    for (d, &y) in d.iter_mut().zip(y) {
        if y <= 0.0 {
            *d = 0.0;
        }
    }
}

/// Σ over rows of a [rows, w] matrix.
fn column_sums(x: &[f32], w: usize) -> Vec<f32> {
    let mut s = vec![0f32; w];
    for row in x.chunks_exact(w) {
        for (a, &v) in s.iter_mut().zip(row) {
            *a += v;
        }
    }
    s
}

/// x ← max(x + b, 0) row by row.
fn bias_relu(x: &mut [f32], b: &[f32]) {
    for row in x.chunks_exact_mut(b.len()) {
        for (v, &b) in row.iter_mut().zip(b) {
            *v = (*v + b).max(0.0);
        }
    }
}

/// out[j] += Σ_m x[j, m]·table[m] over the non-zero x[j, m]: the dense inputs' part of the
/// first layer. They are one-hot codes and flags, a few non-zero per row, so this is a few
/// row additions where a matrix product would multiply mostly zeros.
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn add_sparse_product(x: &[f32], width: usize, table: &[f32], h: usize, out: &mut [f32]) {
    for (xj, o) in x.chunks_exact(width).zip(out.chunks_exact_mut(h)) {
        for (m, &v) in xj.iter().enumerate() {
            if v != 0.0 {
                for (a, &w) in o.iter_mut().zip(&table[m * h..(m + 1) * h]) {
                    *a += v * w;
                }
            }
        }
    }
}

/// grad_table[m] += Σ_j x[j, m]·grad[j]: the backward of [`add_sparse_product`] for its table.
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn sparse_product_grad(x: &[f32], width: usize, grad: &[f32], h: usize, grad_table: &mut [f32]) {
    for (xj, g) in x.chunks_exact(width).zip(grad.chunks_exact(h)) {
        for (m, &v) in xj.iter().enumerate() {
            if v != 0.0 {
                for (a, &d) in grad_table[m * h..(m + 1) * h].iter_mut().zip(g) {
                    *a += v * d;
                }
            }
        }
    }
}

/// Runs `f` on the values of an f32 CPU tensor without copying them (a strided view is made
/// contiguous first).
pub fn with_values<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    if !t.is_contiguous() {
        return with_values(&t.contiguous()?, f);
    }
    let (storage, layout) = t.storage_and_layout();
    let (start, end) = layout.contiguous_offsets().ok_or_else(|| AgentError::Invalid("a contiguous tensor without contiguous offsets".into()))?;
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
            let obs: Vec<u8> = (0..spec.obs_len()).map(|i| if i < spec.cells { rng.below(NUM_OBJECTS) as u8 } else { rng.below(3) as u8 }).collect();
            let chain = Chain::new(&[rng.below(3) as u8, rng.below(3) as u8]).unwrap();
            rows.push(spec, &obs, &chain);
        }
        rows
    }

    fn close(got: &[f32], want: &[f32], what: &str) {
        assert_eq!(got.len(), want.len(), "{what}");
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!((g - w).abs() <= 1e-5 + 1e-4 * w.abs(), "{what}[{i}]: by hand {g}, candle {w}");
        }
    }

    /// The high-level shape of the same domain: no chain slots, one output per chain (5, an
    /// odd count).
    fn high_spec() -> Spec {
        let low = spec();
        Spec { max_order: 0, actions: 5, ..low }
    }

    #[test]
    fn the_hand_forward_and_backward_match_candle_autograd() {
        for spec in [spec(), high_spec()] {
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
        let g: Vec<f32> = (0..n * a).map(|_| (rng.unit_f64() * 2.0 - 1.0) as f32).collect();
        let store = (&q * Tensor::from_slice(&g, (n, a), &Device::Cpu).unwrap()).unwrap().sum_all().unwrap().backward().unwrap();
        // By hand.
        let pre = params.first_layer_host(&params.host_projections().unwrap(), &rows.cells, None, &rows.extra).unwrap();
        let act = params.forward_host(pre, n).unwrap();
        close(&act.q.values, &q.flatten_all().unwrap().to_vec1::<f32>().unwrap(), "ψ");
        let mut grads: Vec<Vec<f32>> = shapes(&spec).iter().map(|s| vec![0.0; s.iter().product()]).collect();
        let d_pre = params.backward_host(&act, &g, &mut grads).unwrap();
        sparse_product_grad(&rows.extra, spec.extra(), &d_pre, spec.hidden, &mut grads[L1_EXTRA]);
        let (low, high) = grads.split_at_mut(L1_CELLS);
        let e = params.tensors[EMBED].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let w1 = params.tensors[L1_CELLS].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let sq = first_layer_grads(&d_pre, &rows.cells, &e, &w1, spec.cells, spec.embed, spec.hidden, &mut high[0], &mut low[EMBED]);
        let plain: f64 = grads[L1_CELLS].iter().map(|&x| (x as f64) * (x as f64)).sum();
        assert!((sq - plain).abs() <= 1e-4 * plain, "Σ dW1²: {sq} formed with it, {plain} after");
        for (i, name) in NAMES.iter().enumerate() {
            let want = store.get(vars[i].as_tensor()).expect("every parameter has a gradient").flatten_all().unwrap().to_vec1::<f32>().unwrap();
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
        let graph = params.forward(&cells, &extra).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        close(&q_rows(&params, &rows).unwrap().values, &graph, "ψ");
    }
}
