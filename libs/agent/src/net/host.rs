//! The host path the learner and the policy take: the first layer from precomputed
//! projections, then the rest of the forward pass and its hand-derived backward, with only the
//! matrix products in candle.

use candle_core::Tensor;

use super::graph::gather_sum;
use super::*;

impl Params {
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
        let (vb, ab) = (
            with_values(&self.tensors[VALUE_B], |b| b[0])?,
            with_values(&self.tensors[ADV_B], <[f32]>::to_vec)?,
        );
        let n = self.spec.actions;
        let mut q = QRows {
            actions: n,
            values: Vec::with_capacity(rows * n),
        };
        let parents = self.spec.parents;
        let shared = !parents.is_none();
        let mut raw = Vec::with_capacity(if shared { n } else { 0 });
        with_values(&h2.matmul(&heads)?, |o| {
            for r in o.chunks_exact(1 + n) {
                let at = q.values.len();
                q.values
                    .extend(r[1..].iter().zip(&ab).map(|(&x, &b)| x + b));
                let adv = &mut q.values[at..];
                if shared {
                    // u_a = A_a + A_parent(a).
                    raw.clear();
                    raw.extend_from_slice(adv);
                    for (a, u) in adv.iter_mut().enumerate() {
                        if let Some(p) = parents.of(a) {
                            *u += raw[p];
                        }
                    }
                }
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
    pub fn backward_host(
        &self,
        act: &Activations,
        g: &[f32],
        grads: &mut [Vec<f32>],
    ) -> Result<Vec<f32>> {
        let (rows, h, n) = (act.q.len(), self.spec.hidden, self.spec.actions);
        let k = 1 + n;
        // ψ = v + u − mean(u), u_a = A_a + A_parent(a): dv = Σ_a g, du = g − mean(g), and
        // dA_a = du_a + Σ of du over the actions whose parent a is.
        let mut d_out = vec![0f32; rows * k];
        let (mut d_vb, mut d_ab) = (0f32, vec![0f32; n]);
        let parents = self.spec.parents;
        let shared = !parents.is_none();
        for (gj, dj) in g.chunks_exact(n).zip(d_out.chunks_exact_mut(k)) {
            let dv: f32 = gj.iter().sum();
            let mean = dv / n as f32;
            dj[0] = dv;
            d_vb += dv;
            for (a, &ga) in gj.iter().enumerate() {
                dj[1 + a] += ga - mean;
                if shared {
                    if let Some(p) = parents.of(a) {
                        dj[1 + p] += ga - mean;
                    }
                }
            }
            for (d, x) in d_ab.iter_mut().zip(&dj[1..]) {
                *d += x;
            }
        }
        set(&mut grads[VALUE_B], &[d_vb]);
        set(&mut grads[ADV_B], &d_ab);
        let d_out = Tensor::from_vec(d_out, (rows, k), &Device::Cpu)?;
        with_values(&act.h2.t()?.matmul(&d_out)?, |dh| {
            set(
                &mut grads[VALUE_W],
                &dh.chunks_exact(k).map(|r| r[0]).collect::<Vec<_>>(),
            );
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
    /// [`Params::projections`] computes, by hand), of [`Spec::projection_rows`] rows: none
    /// without the per-position encodings, where nothing reads it.
    pub fn host_projections(&self) -> Result<Vec<f32>> {
        let s = &self.spec;
        let mut out = vec![0f32; s.projection_rows() * s.hidden];
        self.host_projections_into(None, &mut out)?;
        Ok(out)
    }

    /// The projections of the (cell, object) pairs `want` marks (all without it) into `out`, a
    /// table of [`Params::host_projections`]'s shape; other rows are left as they were.
    /// Without the per-position encodings (`Spec::positions` false) nothing reads them: `out`
    /// is left as it is.
    pub fn host_projections_into(&self, want: Option<&[bool]>, out: &mut [f32]) -> Result<()> {
        let s = &self.spec;
        if !s.positions {
            return Ok(());
        }
        with_values(&self.tensors[EMBED], |e| {
            with_values(&self.tensors[L1_CELLS], |w1| {
                projections_into(e, w1, want, s.cells, s.embed, s.hidden, out)
            })
        })?
    }

    /// The first layer's product (before its bias) from host projections: the gathered cell
    /// sums, the dense inputs' part and the object set encoder's ([`Params::add_objects`], per row),
    /// [rows, hidden]. `idx` holds the gather indices of
    /// `cells` per group of rows that share their cells (the rows of one transition, one per
    /// chain it is relabelled for), `group[j]` is row j's group (None: a group per row), and
    /// `extra` the rows' dense inputs; each group is gathered once.
    pub fn first_layer_host(
        &self,
        proj: &[f32],
        idx: &[u32],
        group: Option<&[usize]>,
        extra: &[f32],
    ) -> Result<Vec<f32>> {
        Ok(self.first_layer_kept(proj, idx, group, extra)?.0)
    }

    /// As [`Params::first_layer_host`], with what the object set encoder's backward needs
    /// ([`Params::add_objects`]; None without an encoder).
    pub(crate) fn first_layer_kept(
        &self,
        proj: &[f32],
        idx: &[u32],
        group: Option<&[usize]>,
        extra: &[f32],
    ) -> Result<(Vec<f32>, Option<ObjectsKept>)> {
        let s = &self.spec;
        let (rows_p, h) = (s.cells * NUM_OBJECTS, s.hidden);
        let mut pre = if s.positions {
            let mut pre = vec![0f32; (idx.len() / s.cells) * h];
            gather_sum(proj, idx, rows_p, h, s.cells, &mut pre);
            match group {
                Some(group) => {
                    let mut rows = Vec::with_capacity(group.len() * h);
                    for &g in group {
                        rows.extend_from_slice(&pre[g * h..(g + 1) * h]);
                    }
                    rows
                }
                None => pre,
            }
        } else {
            // Nothing gathered: the rows start at zero.
            vec![0f32; group.map_or(idx.len() / s.cells, <[usize]>::len) * h]
        };
        with_values(&self.tensors[L1_EXTRA], |w| {
            add_sparse_product(extra, s.extra(), w, h, &mut pre)
        })?;
        let objects = self.add_objects(idx, group, extra, &mut pre)?;
        Ok((pre, objects))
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

/// d ← d where the ReLU's output y is positive, else 0. A select, not a branch: the signs are
/// random, and the branch's mispredictions cost more than the rest of the backward's host loops.
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
pub(super) fn relu_grad(d: &mut [f32], y: &[f32]) {
    for (d, &y) in d.iter_mut().zip(y) {
        *d = if y > 0.0 { *d } else { 0.0 };
    }
}

/// Σ over rows of a [rows, w] matrix.
pub(super) fn column_sums(x: &[f32], w: usize) -> Vec<f32> {
    let mut s = vec![0f32; w];
    sum_rows_into(&mut s, x);
    s
}

/// acc += Σ over the rows of `x` (width u = acc's).
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
pub(super) fn sum_rows_into(acc: &mut [f32], x: &[f32]) {
    for row in x.chunks_exact(acc.len()) {
        for (a, &v) in acc.iter_mut().zip(row) {
            *a += v;
        }
    }
}

/// x ← max(x + b, 0) row by row.
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
pub(super) fn bias_relu(x: &mut [f32], b: &[f32]) {
    for row in x.chunks_exact_mut(b.len()) {
        for (v, &b) in row.iter_mut().zip(b) {
            *v = (*v + b).max(0.0);
        }
    }
}
