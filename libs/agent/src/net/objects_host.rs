//! The object set encoder ([`super::objects`]) on the host, for the learner and the actors: the
//! same values as its candle graph ([`Params::objects_graph`], which [`Params::forward`] and the
//! tests take), and its backward derived by hand.
//!
//! The graph pads every row to the most objects any observation of the batch has, and its
//! autograd allocates a zeroed gradient for every tensor it reaches and adds into it, computes
//! the gradients of the objects' features and of the dense inputs it never uses, and copies
//! its tensors between ops: with the chain's part added to every object of every row, those
//! tensors are the encoder's largest ([rows × objects, units]). Here the objects of a row are
//! packed one after another (no padding), the products are `gemm` calls on host buffers, and
//! the backward computes only what the parameters need:
//!   forward   A = X·Wx (per observation), D_r = d_r·Wd + b + L_{i(r)} (L: the cells around
//!             the agent, a sum of rows of Wl), H1_{r,o} = ReLU(A_{i(r),o} + D_r),
//!             H2 = ReLU(H1·W2 + b2), P_r = [max_o H2_{r,o}; mean_o H2_{r,o}], out = P·Wp;
//!   backward  dP = dOut·Wpᵀ, dWp = Pᵀ·dOut; dH2 from the pooling (the max's to the first
//!             object holding it); dZ2 = dH2 ⊙ [H2 > 0], db2 = Σ dZ2, dW2 = H1ᵀ·dZ2,
//!             dH1 = dZ2·W2ᵀ; dZ1 = dH1 ⊙ [H1 > 0]; dD_r = Σ_o dZ1_{r,o}, dA_{i,o} = Σ over
//!             the rows r of observation i of dZ1_{r,o}; db = Σ_r dD_r, dWd = dᵀ·dD, dWl from
//!             Σ_{r of i} dD_r at each observation's cells, dWx = Xᵀ·dA.

use super::host::{bias_relu, column_sums, relu_grad, sum_rows_into};
use super::kernels::{add_sparse_product, matmul, sparse_product_grad};
use super::objects::{local_hot, object_features, object_width};
use super::*;

/// What the encoder's host forward keeps for its backward.
pub(crate) struct ObjectsKept {
    /// [objects, width]: every observation's objects' features, observation after observation.
    x: Vec<f32>,
    /// Where observation i's objects start in `x` (observations + 1 entries).
    start: Vec<usize>,
    /// Each row's observation.
    group: Vec<usize>,
    /// [rows, extra]: the rows' dense inputs.
    extra: Vec<f32>,
    /// [observations × 9]: the hot entries of the cells around the agent (with `object_local`).
    local: Vec<usize>,
    /// Where row r's objects start in `h1` and `h2` (rows + 1 entries).
    row_start: Vec<usize>,
    /// [row objects, units]: the first layer's units per object of each row, and the second's
    /// (empty with one layer).
    h1: Vec<f32>,
    h2: Vec<f32>,
    /// [rows, units]: the object (from the row's first) holding each unit's max.
    argmax: Vec<u32>,
    /// [rows, 2 × units]: the max and the mean.
    pooled: Vec<f32>,
}

/// The encoder's weights as host copies, in [`names`] order's roles.
struct Weights {
    b: Vec<f32>,
    wd: Vec<f32>,
    wp: Vec<f32>,
    wx: Vec<f32>,
    second: Option<(Vec<f32>, Vec<f32>)>,
    wl: Option<Vec<f32>>,
}

/// out[j] = max(a[j] + d[j mod u], 0) over `out`, a whole number of rows of d's width u.
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
fn add_relu_rows(out: &mut [f32], a: &[f32], d: &[f32]) {
    for (o, a) in out.chunks_exact_mut(d.len()).zip(a.chunks_exact(d.len())) {
        for ((o, &a), &d) in o.iter_mut().zip(a).zip(d) {
            *o = (a + d).max(0.0);
        }
    }
}

/// The max (with the first row holding it) and the mean of `h`'s rows of width u into `max`,
/// `arg` and `mean`; `h` holds at least one row.
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
fn pool_rows(h: &[f32], max: &mut [f32], arg: &mut [u32], mean: &mut [f32]) {
    let u = max.len();
    max.copy_from_slice(&h[..u]);
    mean.copy_from_slice(&h[..u]);
    arg.fill(0);
    for (o, v) in h.chunks_exact(u).enumerate().skip(1) {
        for (((m, a), s), &x) in max
            .iter_mut()
            .zip(arg.iter_mut())
            .zip(mean.iter_mut())
            .zip(v)
        {
            let more = x > *m;
            *m = if more { x } else { *m };
            *a = if more { o as u32 } else { *a };
            *s += x;
        }
    }
    let inv = 1.0 / (h.len() / u) as f32;
    mean.iter_mut().for_each(|s| *s *= inv);
}

/// acc[j] += x[j mod u] for every row of `acc` (width u = x's).
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
fn add_to_rows(acc: &mut [f32], x: &[f32]) {
    for row in acc.chunks_exact_mut(x.len()) {
        for (a, &v) in row.iter_mut().zip(x) {
            *a += v;
        }
    }
}

/// acc += x elementwise.
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
fn add_into(acc: &mut [f32], x: &[f32]) {
    for (a, &v) in acc.iter_mut().zip(x) {
        *a += v;
    }
}

/// The encoder's weights' places among its parameters (`obj.*` in [`names`] order): b, wd, wp
/// and wx, then b2 and w2 with a second layer, then wl with the cells around the agent.
const B: usize = 0;
const WD: usize = 1;
const WP: usize = 2;
const WX: usize = 3;
const B2: usize = 4;
const W2: usize = 5;

/// Where `obj.wl` is among the encoder's parameters.
fn wl_slot(s: &Spec) -> usize {
    if s.object_layers == 2 {
        W2 + 1
    } else {
        B2
    }
}

impl Params {
    fn object_weights(&self) -> Result<Weights> {
        let s = &self.spec;
        let at = OBJ_NAMES.start;
        let w = &self.tensors[at..at + object_params(s)];
        let v = |t: &Tensor| with_values(t, <[f32]>::to_vec);
        let second = if s.object_layers == 2 {
            Some((v(&w[B2])?, v(&w[W2])?))
        } else {
            None
        };
        let wl = if s.object_local {
            Some(v(&w[wl_slot(s)])?)
        } else {
            None
        };
        Ok(Weights {
            b: v(&w[B])?,
            wd: v(&w[WD])?,
            wp: v(&w[WP])?,
            wx: v(&w[WX])?,
            second,
            wl,
        })
    }

    /// Adds the set encoder's part of the first layer to `pre` ([rows, hidden]): `idx` holds
    /// one observation's gather indices per group, `group[j]` row j's group (None: a group per
    /// row), `extra` the rows' dense inputs. Returns what [`Params::object_grads_of`] needs;
    /// None without an encoder.
    pub(crate) fn add_objects(
        &self,
        idx: &[u32],
        group: Option<&[usize]>,
        extra: &[f32],
        pre: &mut [f32],
    ) -> Result<Option<ObjectsKept>> {
        let s = &self.spec;
        if s.objects == 0 {
            return Ok(None);
        }
        let (u, h, e) = (s.objects, s.hidden, s.extra());
        let (items, rows) = (idx.len() / s.cells, extra.len() / e);
        let group: Vec<usize> = group.map_or_else(|| (0..rows).collect(), <[usize]>::to_vec);
        if group.len() != rows || group.iter().any(|&g| g >= items) || pre.len() != rows * h {
            return Err(AgentError::Invalid(format!(
                "the object encoder got {} rows of groups over {items} observations for {rows} rows of dense inputs and {} of the first layer",
                group.len(),
                pre.len() / h
            )));
        }
        let w = self.object_weights()?;
        let dx = object_width(s);
        let (x, start) = object_features(s, idx);
        let n_obj = start[items];
        let mut a = vec![0f32; n_obj * u];
        matmul(n_obj, u, dx, &mut a, &x, false, &w.wx, false, false);
        // The dense inputs' part per row, with the cells around the agent per observation.
        let mut d = vec![0f32; rows * u];
        add_to_rows(&mut d, &w.b);
        add_sparse_product(extra, e, &w.wd, u, &mut d);
        let local = match &w.wl {
            Some(wl) => {
                let hot = local_hot(s, idx);
                let mut l = vec![0f32; items * u];
                for (l, hot) in l.chunks_exact_mut(u).zip(hot.chunks_exact(9)) {
                    for &j in hot {
                        add_into(l, &wl[j * u..(j + 1) * u]);
                    }
                }
                for (d, &g) in d.chunks_exact_mut(u).zip(&group) {
                    add_into(d, &l[g * u..(g + 1) * u]);
                }
                hot
            }
            None => Vec::new(),
        };
        let mut row_start = Vec::with_capacity(rows + 1);
        row_start.push(0);
        for &g in &group {
            row_start.push(row_start.last().copied().unwrap_or(0) + start[g + 1] - start[g]);
        }
        let n = row_start[rows];
        let mut h1 = vec![0f32; n * u];
        for (r, &g) in group.iter().enumerate() {
            add_relu_rows(
                &mut h1[row_start[r] * u..row_start[r + 1] * u],
                &a[start[g] * u..start[g + 1] * u],
                &d[r * u..(r + 1) * u],
            );
        }
        let h2 = match &w.second {
            Some((b2, w2)) => {
                let mut z = vec![0f32; n * u];
                matmul(n, u, u, &mut z, &h1, false, w2, false, false);
                bias_relu(&mut z, b2);
                z
            }
            None => Vec::new(),
        };
        let top = if w.second.is_some() { &h2 } else { &h1 };
        let (mut pooled, mut argmax) = (vec![0f32; rows * 2 * u], vec![0u32; rows * u]);
        for r in 0..rows {
            if row_start[r + 1] > row_start[r] {
                let (max, mean) = pooled[r * 2 * u..(r + 1) * 2 * u].split_at_mut(u);
                pool_rows(
                    &top[row_start[r] * u..row_start[r + 1] * u],
                    max,
                    &mut argmax[r * u..(r + 1) * u],
                    mean,
                );
            }
        }
        matmul(rows, h, 2 * u, pre, &pooled, false, &w.wp, false, true);
        Ok(Some(ObjectsKept {
            x,
            start,
            group,
            extra: extra.to_vec(),
            local,
            row_start,
            h1,
            h2,
            argmax,
            pooled,
        }))
    }

    /// The backward pass of [`Params::add_objects`]: from dL/dpre per row (`d_pre`, [rows,
    /// hidden]) the gradients of `obj.*`, written into `grads` ([`names`] order), for the
    /// weights `kept` came from.
    pub(crate) fn object_grads_of(
        &self,
        kept: &ObjectsKept,
        d_pre: &[f32],
        grads: &mut [Vec<f32>],
    ) -> Result<()> {
        let s = &self.spec;
        let (u, h, e, dx) = (s.objects, s.hidden, s.extra(), object_width(s));
        let rows = kept.group.len();
        if d_pre.len() != rows * h {
            return Err(AgentError::Invalid(format!(
                "the object encoder kept {rows} rows, got the gradient of {}",
                d_pre.len() / h
            )));
        }
        let w = self.object_weights()?;
        let grads = &mut grads[OBJ_NAMES.start..OBJ_NAMES.start + object_params(s)];
        let resized = |g: &mut Vec<f32>, n: usize| {
            g.clear();
            g.resize(n, 0.0);
        };
        // The pooling's map into the first layer, then the pooling.
        let mut dp = vec![0f32; rows * 2 * u];
        matmul(rows, 2 * u, h, &mut dp, d_pre, false, &w.wp, true, false);
        resized(&mut grads[WP], 2 * u * h);
        matmul(
            2 * u,
            h,
            rows,
            &mut grads[WP],
            &kept.pooled,
            true,
            d_pre,
            false,
            false,
        );
        let n = kept.row_start[rows];
        let mut dt = vec![0f32; n * u];
        for r in 0..rows {
            let (at, end) = (kept.row_start[r], kept.row_start[r + 1]);
            if end == at {
                continue;
            }
            let (d_max, d_mean) = dp[r * 2 * u..(r + 1) * 2 * u].split_at(u);
            let per = 1.0 / (end - at) as f32;
            let block = &mut dt[at * u..end * u];
            let (first, rest) = block.split_at_mut(u);
            for (b, &m) in first.iter_mut().zip(d_mean) {
                *b = m * per;
            }
            for row in rest.chunks_exact_mut(u) {
                row.copy_from_slice(first);
            }
            for (k, (&o, &g)) in kept.argmax[r * u..(r + 1) * u]
                .iter()
                .zip(d_max)
                .enumerate()
            {
                block[o as usize * u + k] += g;
            }
        }
        // The second layer.
        if let Some((_, w2)) = &w.second {
            relu_grad(&mut dt, &kept.h2);
            grads[B2] = column_sums(&dt, u);
            resized(&mut grads[W2], u * u);
            matmul(u, u, n, &mut grads[W2], &kept.h1, true, &dt, false, false);
            let mut dh1 = vec![0f32; n * u];
            matmul(n, u, u, &mut dh1, &dt, false, w2, true, false);
            dt = dh1;
        }
        relu_grad(&mut dt, &kept.h1);
        // The chain's part per row, the objects' part per observation.
        let n_obj = kept.start[kept.start.len() - 1];
        let (mut dd, mut da) = (vec![0f32; rows * u], vec![0f32; n_obj * u]);
        for (r, &g) in kept.group.iter().enumerate() {
            let z = &dt[kept.row_start[r] * u..kept.row_start[r + 1] * u];
            sum_rows_into(&mut dd[r * u..(r + 1) * u], z);
            add_into(&mut da[kept.start[g] * u..kept.start[g + 1] * u], z);
        }
        grads[B] = column_sums(&dd, u);
        resized(&mut grads[WD], e * u);
        sparse_product_grad(&kept.extra, e, &dd, u, &mut grads[WD]);
        resized(&mut grads[WX], dx * u);
        matmul(
            dx,
            u,
            n_obj,
            &mut grads[WX],
            &kept.x,
            true,
            &da,
            false,
            false,
        );
        if s.object_local {
            let k = wl_slot(s);
            let items = kept.start.len() - 1;
            let mut dl = vec![0f32; items * u];
            for (d, &g) in dd.chunks_exact(u).zip(&kept.group) {
                add_into(&mut dl[g * u..(g + 1) * u], d);
            }
            resized(&mut grads[k], objects::LOCAL_WIDTH * u);
            for (d, hot) in dl.chunks_exact(u).zip(kept.local.chunks_exact(9)) {
                for &j in hot {
                    add_into(&mut grads[k][j * u..(j + 1) * u], d);
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Chain;
    use sim::{Domain, EnvConfig, Rng, Task};

    /// The host forward and backward against candle's graph of the encoder and its autograd,
    /// on rows grouped by observation (three, two, none and one rows) over observations with
    /// several objects, none, and one; with one layer and two, with and without the cells
    /// around the agent.
    #[test]
    fn the_host_encoder_matches_its_candle_graph_on_grouped_rows_with_and_without_objects() {
        let ego = Spec::new(
            &EnvConfig::new(Task::parse(Domain::Crafting, "wood").unwrap()),
            2,
            3,
            24,
        )
        .unwrap()
        .with_view(crate::spec::View::EgocentricSectors);
        let mut rng = Rng::new(21);
        for spec in [
            ego.with_objects(7),
            ego.with_objects(7).with_object_local(true),
            ego.with_objects(7)
                .with_object_layers(2)
                .with_object_local(true)
                .with_positions(false),
        ] {
            // Random weights throughout, so that the units are on and off in both layers.
            let params = Params::from_flat(
                &spec,
                &(0..param_count(&spec))
                    .map(|_| (rng.unit_f64() - 0.5) as f32)
                    .collect::<Vec<_>>(),
            )
            .unwrap();
            let obs: Vec<Vec<u8>> = (0..4)
                .map(|k| {
                    let mut o: Vec<u8> = (0..spec.obs_len())
                        .map(|i| {
                            if i < spec.grid_cells() {
                                if k == 0 {
                                    [1, 4, 5, 6, 8][rng.below(5)]
                                } else {
                                    1
                                }
                            } else {
                                rng.below(2) as u8
                            }
                        })
                        .collect();
                    o[rng.below(spec.grid_cells())] = sim::OBS_AGENT;
                    if k == 3 {
                        let at = (0..spec.grid_cells()).find(|&i| o[i] == 1).unwrap();
                        o[at] = 7;
                    }
                    o
                })
                .collect();
            let chains = [
                Chain::single(0),
                Chain::new(&[0, 3]).unwrap(),
                Chain::new(&[2, 4]).unwrap(),
            ];
            let (mut idx, mut extra, mut group) = (Vec::new(), Vec::new(), Vec::new());
            for (i, (o, n)) in obs.iter().zip([3, 2, 0, 1]).enumerate() {
                let mut e = Vec::new();
                spec.encode(o, &chains[0], &mut idx, &mut e);
                for c in &chains[..n] {
                    spec.encode(o, c, &mut Vec::new(), &mut extra);
                    group.push(i);
                }
            }
            let (rows, h) = (group.len(), spec.hidden);
            let mut pre = vec![0f32; rows * h];
            let kept = params
                .add_objects(&idx, Some(&group), &extra, &mut pre)
                .unwrap()
                .expect("an encoder");
            let at = OBJ_NAMES.start;
            let graph = params
                .objects_graph(
                    &params.tensors[at..at + object_params(&spec)],
                    &idx,
                    Some(&group),
                    &extra,
                )
                .unwrap()
                .unwrap();
            let want = graph.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for (j, (g, w)) in pre.iter().zip(&want).enumerate() {
                assert!(
                    (g - w).abs() <= 1e-5 + 1e-4 * w.abs(),
                    "out[{j}]: host {g}, candle {w}"
                );
            }
            let d_pre: Vec<f32> = (0..rows * h)
                .map(|_| (rng.unit_f64() * 2.0 - 1.0) as f32)
                .collect();
            let fresh = || {
                shapes(&spec)
                    .iter()
                    .map(|s| vec![0f32; s.iter().product()])
                    .collect::<Vec<_>>()
            };
            let (mut host, mut candle) = (fresh(), fresh());
            params.object_grads_of(&kept, &d_pre, &mut host).unwrap();
            params
                .object_grads(&idx, Some(&group), &extra, &d_pre, &mut candle)
                .unwrap();
            for i in at..at + object_params(&spec) {
                let name = names(&spec)[i];
                assert_eq!(host[i].len(), candle[i].len(), "{name}");
                assert!(
                    host[i].iter().any(|&g| g != 0.0),
                    "d/d {name} is not all zero"
                );
                for (j, (g, w)) in host[i].iter().zip(&candle[i]).enumerate() {
                    assert!(
                        (g - w).abs() <= 1e-5 + 1e-4 * w.abs(),
                        "d/d {name}[{j}]: host {g}, candle {w}"
                    );
                }
            }
        }
    }
}
