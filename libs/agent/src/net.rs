//! The UVFA Q-network ψ(s, a, g1 → … → gn) in candle (paper A.5, DESIGN.md).
//!
//! Input: the flattened per-cell object embeddings, then the dense inputs of [`Spec::encode`].
//! A 3-layer MLP: input → hidden → hidden → dueling head (value + advantage − mean advantage).
//!
//! The first layer is computed exactly but cheaply (NOTES.md): with W1 split per cell as W1_p,
//! the flattened-embedding product is Σ_p W1_p·E[o_p]; the projections P[p, o] = W1_p·E[o] are
//! computed once per forward (cells × objects × embed × hidden, independent of the batch) and a
//! batch gathers and sums its rows. Values and gradients are those of the dense form.

use candle_core::{CpuStorage, CustomOp2, DType, Device, Layout, Shape, Tensor, Var};
use sim::Rng;

use crate::spec::{Spec, NUM_ACTIONS, NUM_OBJECTS};
use crate::{AgentError, Result};

/// Parameter names, sorted (the order of every flat vector, checkpoint and weights message).
pub const NAMES: [&str; 10] = ["adv.b", "adv.w", "embed", "l1.b", "l1.cells", "l1.extra", "l2.b", "l2.w", "value.b", "value.w"];

pub fn shapes(spec: &Spec) -> [Vec<usize>; 10] {
    let h = spec.hidden;
    [
        vec![NUM_ACTIONS],
        vec![h, NUM_ACTIONS],
        vec![NUM_OBJECTS, spec.embed],
        vec![h],
        vec![spec.cells, spec.embed, h],
        vec![spec.extra(), h],
        vec![h],
        vec![h, h],
        vec![1],
        vec![h, 1],
    ]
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
        let mut rng = Rng::derived(seed, 0x5EED_0F_4E7);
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

    pub fn detach(&self) -> Params {
        Params { spec: self.spec, tensors: self.tensors.iter().map(|t| t.detach()).collect() }
    }

    /// ψ(s, ·, chain) for a batch: `cells` holds `rows × spec.cells` gather indices and `extra`
    /// `rows × spec.extra()` dense inputs (both from [`Spec::encode`]). Returns [rows, 7].
    pub fn forward(&self, cells: &Tensor, extra: &Tensor) -> Result<Tensor> {
        self.forward_with(&self.projections()?, cells, extra)
    }

    /// [`Params::forward`] with the first layer's projections already computed (they depend on
    /// the weights only, so one set serves every batch until the weights change).
    pub fn forward_with(&self, proj: &Tensor, cells: &Tensor, extra: &Tensor) -> Result<Tensor> {
        self.forward_gathered(&self.gather(proj, cells, extra.dim(0)?)?, extra)
    }

    /// The first layer's cell part for `rows` rows: Σ_p P[idx[b, p]], [rows, hidden].
    pub fn gather(&self, proj: &Tensor, cells: &Tensor, rows: usize) -> Result<Tensor> {
        Ok(proj.apply_op2(&cells.reshape((rows, self.spec.cells))?, GatherSum)?)
    }

    /// The network from the gathered cell sums on.
    pub fn forward_gathered(&self, gathered: &Tensor, extra: &Tensor) -> Result<Tensor> {
        let h1 = (gathered + extra.matmul(self.get("l1.extra"))?)?.broadcast_add(self.get("l1.b"))?.relu()?;
        let h2 = h1.matmul(self.get("l2.w"))?.broadcast_add(self.get("l2.b"))?.relu()?;
        let value = h2.matmul(self.get("value.w"))?.broadcast_add(self.get("value.b"))?;
        let adv = h2.matmul(self.get("adv.w"))?.broadcast_add(self.get("adv.b"))?;
        let q = adv.broadcast_sub(&adv.mean_keepdim(1)?)?.broadcast_add(&value)?;
        Ok(q)
    }

    /// P[p·NUM_OBJECTS + o] = W1_p · E[o]: [cells × objects, hidden].
    pub fn projections(&self) -> Result<Tensor> {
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

    pub fn tensors(&self, spec: &Spec) -> Result<(Tensor, Tensor)> {
        let cells = Tensor::from_slice(&self.cells, self.cells.len(), &Device::Cpu)?;
        let extra = Tensor::from_slice(&self.extra, (self.n, spec.extra()), &Device::Cpu)?;
        Ok((cells, extra))
    }
}

/// Q values of a batch as host rows.
pub fn q_rows(params: &Params, rows: &Rows) -> Result<Vec<[f32; NUM_ACTIONS]>> {
    if rows.n == 0 {
        return Ok(Vec::new());
    }
    q_rows_with(params, &params.projections()?, rows)
}

/// [`q_rows`] with the projections of `params` given.
pub fn q_rows_with(params: &Params, proj: &Tensor, rows: &Rows) -> Result<Vec<[f32; NUM_ACTIONS]>> {
    if rows.n == 0 {
        return Ok(Vec::new());
    }
    let (cells, extra) = rows.tensors(&params.spec)?;
    let q = params.forward_with(proj, &cells, &extra)?.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    Ok(q.chunks_exact(NUM_ACTIONS).map(|c| c.try_into().unwrap()).collect())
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
}

impl Policy {
    pub fn new(params: Params, version: u64) -> Policy {
        Policy { params, version, rows: Rows::default() }
    }

    /// One action per (observation, chain); with probability `epsilon` a uniform one.
    pub fn act(&mut self, batch: &[(&[u8], crate::Chain)], epsilon: f64, rng: &mut Rng, out: &mut Vec<u8>) -> Result<()> {
        out.clear();
        self.rows.clear();
        for (obs, chain) in batch {
            self.rows.push(&self.params.spec, obs, chain);
        }
        let q = q_rows(&self.params, &self.rows)?;
        for row in &q {
            let greedy = argmax(row) as u8;
            out.push(if epsilon > 0.0 && rng.chance(epsilon) { rng.below(NUM_ACTIONS) as u8 } else { greedy });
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

/// out[b] += Σ_p table[idx[b, p]] (rows of width `h`).
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
fn gather_sum(table: &[f32], idx: &[u32], rows_t: usize, h: usize, cells: usize, out: &mut [f32]) {
    for (i, o) in out.chunks_exact_mut(h).enumerate() {
        for &r in &idx[i * cells..(i + 1) * cells] {
            let r = (r as usize).min(rows_t - 1);
            for (acc, &v) in o.iter_mut().zip(&table[r * h..(r + 1) * h]) {
                *acc += v;
            }
        }
    }
}

/// grad_table[idx[b, p]] += grad[b]: the gather's backward.
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn scatter_sum(grad: &[f32], idx: &[u32], rows_t: usize, h: usize, cells: usize, gt: &mut [f32]) {
    for (i, gi) in grad.chunks_exact(h).enumerate() {
        for &r in &idx[i * cells..(i + 1) * cells] {
            let r = (r as usize).min(rows_t - 1);
            for (acc, &v) in gt[r * h..(r + 1) * h].iter_mut().zip(gi) {
                *acc += v;
            }
        }
    }
}

/// The gradients of `l1.cells` (W1, [cells, embed, hidden]) and `embed` (E, [objects, embed])
/// from the gradient of the projections dP ([cells × objects, hidden]), by hand: with
/// P[p, o] = Σ_k E[o, k]·W1[p, k], dW1[p, k] = Σ_o E[o, k]·dP[p, o] and
/// dE[o, k] = Σ_p ⟨dP[p, o], W1[p, k]⟩. Pairs (p, o) that no row of the batch holds have
/// dP = 0 and are skipped.
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn first_layer_grads(d_proj: &[f32], e: &[f32], w1: &[f32], cells: usize, embed: usize, h: usize, d_w1: &mut [f32], d_e: &mut [f32]) {
    for p in 0..cells {
        for o in 0..NUM_OBJECTS {
            let dp = &d_proj[(p * NUM_OBJECTS + o) * h..(p * NUM_OBJECTS + o + 1) * h];
            if dp.iter().all(|&x| x == 0.0) {
                continue;
            }
            for k in 0..embed {
                let at = (p * embed + k) * h;
                let e_ok = e[o * embed + k];
                for (dw, &d) in d_w1[at..at + h].iter_mut().zip(dp) {
                    *dw += e_ok * d;
                }
                // Sixteen independent lanes: one running sum would not vectorise.
                let mut lanes = [0f32; 16];
                let (w_chunks, d_chunks) = (w1[at..at + h].chunks_exact(16), dp.chunks_exact(16));
                let tail: f32 = w_chunks.remainder().iter().zip(d_chunks.remainder()).map(|(&w, &d)| w * d).sum();
                for (wc, dc) in w_chunks.zip(d_chunks) {
                    for ((l, &w), &d) in lanes.iter_mut().zip(wc).zip(dc) {
                        *l += w * d;
                    }
                }
                d_e[o * embed + k] += lanes.iter().sum::<f32>() + tail;
            }
        }
    }
}
