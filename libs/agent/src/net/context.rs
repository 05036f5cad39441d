//! The context encoder (`Spec::context` channels; none in the paper's network): what lies
//! around each object, with weights shared by every cell.
//!
//! For an object cell p of kind k (ids 4–9) among the observation's objects O:
//!   z_p = b[k] + Σ_{q ∈ O, q ≠ p} W[k, kind(q), offset(q − p)],  c_p = ReLU(z_p)  (C channels)
//! and the cell's embedding E[o_p] gains Aᵀc_p (A = `ctx.a`, C × embed), which the first layer
//! reads through the position's own weights as it reads E[o_p]: it adds W1_p·Aᵀc_p to the cells'
//! gathered projections. The kernel W is a convolution as wide as the grid taken at the object
//! cells only: "a tree with a toolshed three cells to its left" is one weight wherever the tree
//! lies, where the per-position encodings of the paper's first layer must learn each pair of
//! positions on its own. Offsets are along the rows and columns of the network's positions (the
//! grid's, or the egocentric window's, turning with the agent).
//!
//! With `Spec::context_nearest` the sum runs, per kind, over the objects of that kind nearest to
//! p only (by steps along rows and columns; every one at the least distance): what a pair's
//! look-ahead needs of each candidate target is where the next skill's nearest target lies from
//! it, which a sum over every object of that kind mixes with the others.
//!
//! A layout holds a dozen objects, so the encoder costs a few thousand multiply-adds per
//! observation besides an embed × hidden product per object, and a few ten thousand weights;
//! the learner computes it once per observation as it does the cells' gather
//! ([`Params::first_layer_host`]).

use candle_core::Tensor;

use super::*;
use crate::spec::SECTOR_IDS;

/// The objects of one observation's gather indices (index p·NUM_OBJECTS + o per position):
/// their positions and kinds (o − 4), in position order.
pub(super) fn objects(idx: &[u32], out: &mut Vec<(usize, usize)>) {
    out.clear();
    for (p, &g) in idx.iter().enumerate() {
        let o = g as usize % NUM_OBJECTS;
        if SECTOR_IDS.contains(&o) {
            out.push((p, o - SECTOR_IDS.start));
        }
    }
}

/// The kernel's offset index of position q seen from p (rows and columns of
/// `Spec::position_grid`), None beyond the kernel's span.
fn offset(spec: &Spec, p: usize, q: usize) -> Option<usize> {
    let (_, cols) = spec.position_grid();
    let span = spec.context_span() as i64;
    let half = span / 2;
    let (dr, dc) = ((q / cols) as i64 - (p / cols) as i64, (q % cols) as i64 - (p % cols) as i64);
    ((-half..=half).contains(&dr) && (-half..=half).contains(&dc)).then(|| ((dr + half) * span + dc + half) as usize)
}

/// Where the kernel weights of (kind `k` at p, kind `kq` at `off`) start in `ctx.w`.
fn kernel_at(spec: &Spec, k: usize, kq: usize, off: usize) -> usize {
    let span2 = spec.context_span() * spec.context_span();
    ((k * CONTEXT_KINDS + kq) * span2 + off) * spec.context
}

/// Steps between positions p and q along the rows and columns of `Spec::position_grid`.
pub(super) fn steps(spec: &Spec, p: usize, q: usize) -> usize {
    let (_, cols) = spec.position_grid();
    (p / cols).abs_diff(q / cols) + (p % cols).abs_diff(q % cols)
}

/// Where the kernel rows of the objects around object (p, k) of `objs` start in `ctx.w`: one
/// per other object within the kernel's span; with `Spec::context_nearest`, only those of each
/// kind that lie nearest to p (every one at the least distance).
fn kernel_rows<'a>(spec: &'a Spec, objs: &'a [(usize, usize)], (p, k): (usize, usize)) -> impl Iterator<Item = usize> + 'a {
    let mut nearest = [usize::MAX; CONTEXT_KINDS];
    if spec.context_nearest {
        for &(q, kq) in objs.iter().filter(|&&(q, _)| q != p) {
            nearest[kq] = nearest[kq].min(steps(spec, p, q));
        }
    }
    objs.iter()
        .filter(move |&&(q, kq)| q != p && (!spec.context_nearest || steps(spec, p, q) == nearest[kq]))
        .filter_map(move |&(q, kq)| offset(spec, p, q).map(|off| kernel_at(spec, k, kq, off)))
}

/// Σ x·y in eight lanes (one running sum would be a chain of dependent adds).
fn dot(x: &[f32], y: &[f32]) -> f32 {
    let mut lanes = [0f32; 8];
    let (xc, yc) = (x.chunks_exact(8), y.chunks_exact(8));
    let tail: f32 = xc.remainder().iter().zip(yc.remainder()).map(|(a, b)| a * b).sum();
    for (a, b) in xc.zip(yc) {
        for ((l, &a), &b) in lanes.iter_mut().zip(a).zip(b) {
            *l += a * b;
        }
    }
    lanes.iter().sum::<f32>() + tail
}

/// A cell's embedding shift Aᵀ ReLU(z) (`a`: [C, embed]) into `out` (embed).
fn embedding_shift(a: &[f32], z: &[f32], e: usize, out: &mut [f32]) {
    out.fill(0.0);
    for (&zc, row) in z.iter().zip(a.chunks_exact(e)).filter(|(zc, _)| **zc > 0.0) {
        for (o, &x) in out.iter_mut().zip(row) {
            *o += zc * x;
        }
    }
}

/// z of every object of `objs` ([objects, C], before the ReLU).
fn pre_activations(spec: &Spec, w: &[f32], b: &[f32], objs: &[(usize, usize)], z: &mut Vec<f32>) {
    let c = spec.context;
    z.clear();
    for &(p, k) in objs {
        let at = z.len();
        z.extend_from_slice(&b[k * c..(k + 1) * c]);
        for from in kernel_rows(spec, objs, (p, k)) {
            for (a, &v) in z[at..].iter_mut().zip(&w[from..from + c]) {
                *a += v;
            }
        }
    }
}

impl Params {
    /// Runs `f` on the values of the kernel `ctx.w`, the biases `ctx.b`, the map `ctx.a` and
    /// the first layer's `l1.cells`, in that order.
    fn with_context_values<R>(&self, f: impl FnOnce(&[f32], &[f32], &[f32], &[f32]) -> R) -> Result<R> {
        with_values(&self.tensors[CTX_W], |w| {
            with_values(&self.tensors[CTX_B], |b| with_values(&self.tensors[CTX_A], |a| with_values(&self.tensors[L1_CELLS], |w1| f(w, b, a, w1))))
        })???
    }

    /// Adds the context features' first-layer product to `pre` ([groups, hidden]), one group
    /// of `spec.cells` gather indices in `idx` per row of `pre`. Nothing without an encoder.
    pub(crate) fn add_context(&self, idx: &[u32], pre: &mut [f32]) -> Result<()> {
        let s = &self.spec;
        if s.context == 0 {
            return Ok(());
        }
        let (e, h) = (s.embed, s.hidden);
        let (mut objs, mut z, mut emb) = (Vec::new(), Vec::new(), vec![0f32; e]);
        self.with_context_values(|w, b, a, w1| {
            for (cells, out) in idx.chunks_exact(s.cells).zip(pre.chunks_exact_mut(h)) {
                objects(cells, &mut objs);
                pre_activations(s, w, b, &objs, &mut z);
                for (&(p, _), zp) in objs.iter().zip(z.chunks_exact(s.context)) {
                    embedding_shift(a, zp, e, &mut emb);
                    for (j, &v) in emb.iter().enumerate() {
                        let row = &w1[(p * e + j) * h..(p * e + j + 1) * h];
                        for (o, &x) in out.iter_mut().zip(row) {
                            *o += v * x;
                        }
                    }
                }
            }
        })?;
        Ok(())
    }

    /// The backward pass of [`Params::add_context`]: from dL/dpre per group (`d_pre`, [groups,
    /// hidden]) the gradients of `ctx.*`, written into `grads` (NAMES order; cleared first), and
    /// the shifted embeddings' part of `l1.cells`'s, added to what `grads` holds. Returns
    /// Σ d(l1.cells)² of the result when there is an encoder. ReLU passes the gradient where its
    /// output is positive.
    pub(crate) fn context_grads(&self, idx: &[u32], d_pre: &[f32], grads: &mut [Vec<f32>]) -> Result<Option<f64>> {
        let s = &self.spec;
        if s.context == 0 {
            return Ok(None);
        }
        let (c, e, h) = (s.context, s.embed, s.hidden);
        let (low, high) = grads.split_at_mut(CTX_A);
        let d_cells = &mut low[L1_CELLS];
        let [da, db, dw, ..] = high else { return Err(crate::AgentError::Invalid("the context encoder has three parameters".into())) };
        for g in [&mut *da, &mut *db, &mut *dw] {
            g.fill(0.0);
        }
        let (mut objs, mut z, mut emb, mut d_emb, mut dz) = (Vec::new(), Vec::new(), vec![0f32; e], vec![0f32; e], vec![0f32; c]);
        self.with_context_values(|w, b, a, w1| {
            for (cells, d) in idx.chunks_exact(s.cells).zip(d_pre.chunks_exact(h)) {
                objects(cells, &mut objs);
                pre_activations(s, w, b, &objs, &mut z);
                for (&(p, k), zp) in objs.iter().zip(z.chunks_exact(c)) {
                    embedding_shift(a, zp, e, &mut emb);
                    // d(l1.cells)_p += shift ⊗ d; d shift = W1_p·d.
                    for (j, (&v, de)) in emb.iter().zip(d_emb.iter_mut()).enumerate() {
                        let at = (p * e + j) * h;
                        for (g, &dh) in d_cells[at..at + h].iter_mut().zip(d) {
                            *g += v * dh;
                        }
                        *de = dot(&w1[at..at + h], d);
                    }
                    // shift = Aᵀ ReLU(z): dA = ReLU(z) ⊗ d shift, dz = (A·d shift) where z > 0.
                    for (ch, (&zc, dzc)) in zp.iter().zip(dz.iter_mut()).enumerate() {
                        *dzc = 0.0;
                        if zc <= 0.0 {
                            continue;
                        }
                        let row = &a[ch * e..(ch + 1) * e];
                        for ((g, &x), &de) in da[ch * e..(ch + 1) * e].iter_mut().zip(row).zip(&d_emb) {
                            *g += zc * de;
                            *dzc += x * de;
                        }
                    }
                    for (g, &v) in db[k * c..(k + 1) * c].iter_mut().zip(&dz) {
                        *g += v;
                    }
                    for from in kernel_rows(s, &objs, (p, k)) {
                        for (g, &v) in dw[from..from + c].iter_mut().zip(&dz) {
                            *g += v;
                        }
                    }
                }
            }
        })?;
        Ok(Some(crate::adam::sum_squares(d_cells)))
    }

    /// The context features' first-layer product as a candle graph ([rows, hidden]; zeros
    /// without an encoder), for [`Params::forward`]: gathers and one-hot sums of candle ops
    /// that autograd goes through, which the tests hold the host path to.
    pub(crate) fn context_graph(&self, cells: &Tensor, rows: usize) -> Result<Tensor> {
        let s = &self.spec;
        let (c, h) = (s.context, s.hidden);
        if c == 0 {
            return Ok(Tensor::zeros((rows, h), candle_core::DType::F32, &Device::Cpu)?);
        }
        let idx = cells.flatten_all()?.to_vec1::<u32>()?;
        // One slot per object of every row; one pair per (object, object around it).
        let (mut slot_row, mut slot_pos, mut slot_kind, mut pair_w, mut pair_slot) = (vec![], vec![], vec![], vec![], vec![]);
        let mut objs = Vec::new();
        for (r, row) in idx.chunks_exact(s.cells).enumerate() {
            objects(row, &mut objs);
            let first = slot_row.len();
            for (i, &(p, k)) in objs.iter().enumerate() {
                slot_row.push(r);
                slot_pos.push(p as u32);
                slot_kind.push(k as u32);
                for from in kernel_rows(s, &objs, (p, k)) {
                    pair_w.push((from / c) as u32);
                    pair_slot.push(first + i);
                }
            }
        }
        let (n_slots, n_pairs) = (slot_row.len(), pair_w.len());
        if n_slots == 0 {
            return Ok(Tensor::zeros((rows, h), candle_core::DType::F32, &Device::Cpu)?);
        }
        let one_hot = |n: usize, m: usize, at: &mut dyn Iterator<Item = (usize, usize)>| -> Result<Tensor> {
            let mut v = vec![0f32; n * m];
            for (i, j) in at {
                v[i * m + j] = 1.0;
            }
            Ok(Tensor::from_vec(v, (n, m), &Device::Cpu)?)
        };
        let u32s = |v: Vec<u32>| {
            let n = v.len();
            Tensor::from_vec(v, n, &Device::Cpu)
        };
        let b = self.tensors[CTX_B].index_select(&u32s(slot_kind)?, 0)?;
        let z = if n_pairs == 0 {
            b
        } else {
            let kernel = self.tensors[CTX_W].reshape((CONTEXT_KINDS * CONTEXT_KINDS * s.context_span() * s.context_span(), c))?;
            let gathered = kernel.index_select(&u32s(pair_w)?, 0)?;
            let sum = one_hot(n_slots, n_pairs, &mut pair_slot.iter().enumerate().map(|(j, &i)| (i, j)))?.matmul(&gathered)?;
            (b + sum)?
        };
        let shift = z.relu()?.matmul(&self.tensors[CTX_A])?;
        let weights = self.tensors[L1_CELLS].reshape((s.cells, s.embed * h))?.index_select(&u32s(slot_pos)?, 0)?.reshape((n_slots, s.embed, h))?;
        let per_slot = shift.unsqueeze(1)?.matmul(&weights)?.squeeze(1)?;
        Ok(one_hot(rows, n_slots, &mut slot_row.iter().enumerate().map(|(j, &r)| (r, j)))?.matmul(&per_slot)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sim::{Domain, EnvConfig, Task};

    /// Reading the nearest objects only, an object reads per kind the ones at the least steps
    /// from it, ties all together; reading every object, it reads them all.
    #[test]
    fn the_nearest_context_reads_per_kind_only_the_nearest_objects() {
        let mut config = EnvConfig::new(Task::parse(Domain::Crafting, "wood").unwrap());
        if let EnvConfig::Crafting(c) = &mut config {
            c.width = 6;
            c.height = 5;
        }
        let spec = Spec::new(&config, 2, 3, 8).unwrap().with_context(2);
        // Positions on the 6-wide grid: a tree (kind 0) at 0; toolsheds (kind 3) at 1 (one step),
        // 4 (four steps) and 6 (one step, below the tree); a workbench (kind 4) at 11.
        let objs = [(0, 0), (1, 3), (4, 3), (6, 3), (11, 4)];
        let read = |nearest: bool, at: usize| -> Vec<usize> {
            let spec = spec.with_context_nearest(nearest);
            let mut rows: Vec<usize> = kernel_rows(&spec, &objs, objs[at]).collect();
            rows.sort();
            rows
        };
        let row = |of: usize, q: usize| kernel_at(&spec, objs[of].1, objs[q].1, offset(&spec, objs[of].0, objs[q].0).unwrap());
        let sorted = |mut v: Vec<usize>| {
            v.sort();
            v
        };
        // The tree: both toolsheds one step away, and the workbench.
        assert_eq!(read(true, 0), sorted(vec![row(0, 1), row(0, 3), row(0, 4)]));
        assert_eq!(read(false, 0), sorted(vec![row(0, 1), row(0, 2), row(0, 3), row(0, 4)]));
        // The far toolshed: the tree (its only one), the nearest other toolshed (at 1, three
        // steps; the one at 6 is five), the workbench.
        assert_eq!(read(true, 2), sorted(vec![row(2, 0), row(2, 1), row(2, 4)]));
        assert_eq!(read(false, 2).len(), 4);
    }
}
