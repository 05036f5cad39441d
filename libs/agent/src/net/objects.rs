//! The object set encoder (`Spec::objects` units; none in the paper's network): every object
//! of the egocentric view valued on its own under the row's chain, then pooled.
//!
//! Each object o (ids 4–9) of a row's view is one vector x_o: its kind (one-hot), where it lies
//! from the agent (one-hot ahead/behind and right/left over the window, the two offsets and
//! their steps, scaled), and the steps from it to the nearest other object of each kind (scaled;
//! 1 where there is none). One layer shared by every object reads it with the row's dense inputs
//! d (sector counts, flags, sketch, task, and the chain's slots):
//!   u_o = ReLU(Wx x_o + Wd d + b)      (`Spec::objects` units)
//! and the first layer gains [max_o u_o; mean_o u_o] · Wp on top of the paper's per-position
//! projections. With the chain inside u_o, a unit can value "a tree two steps ahead whose nearest
//! workbench lies three steps further" for wood → workbench and ignore it for wood alone: what a
//! pair's look-ahead needs of each candidate target, the same wherever the tree lies. The paper's
//! per-position encodings must learn each pair of positions on its own, and in probes held about
//! 0.65 of the look-ahead where a set encoder held 0.94 (docs/findings.md).
//!
//! Cost: Wx x_o once per observation, Wd d once per row, then objects × units additions and a
//! max per row: a few ten thousand operations a row besides the two small products. The graph is
//! candle's, so its gradients are candle autograd's ([`Params::object_grads`]).

use candle_core::{CpuStorage, CustomOp2, Layout, Shape, Tensor};

use super::graph::contiguous;

use super::*;
use crate::spec::{OBJECT_KINDS, SECTOR_IDS};

/// The objects of one observation's gather indices (index p·NUM_OBJECTS + o per position):
/// their positions and kinds (o − 4), in position order.
fn objects(idx: &[u32], out: &mut Vec<(usize, usize)>) {
    out.clear();
    for (p, &g) in idx.iter().enumerate() {
        let o = g as usize % NUM_OBJECTS;
        if SECTOR_IDS.contains(&o) {
            out.push((p, o - SECTOR_IDS.start));
        }
    }
}

/// Steps between positions p and q along the rows and columns of `Spec::position_grid`.
fn steps(spec: &Spec, p: usize, q: usize) -> usize {
    let (_, cols) = spec.position_grid();
    (p / cols).abs_diff(q / cols) + (p % cols).abs_diff(q % cols)
}

/// The width of an object's features on the view `spec`: kind, ahead and right one-hot, three
/// scaled offsets, the steps to the nearest object of each kind.
pub fn object_width(spec: &Spec) -> usize {
    let (side, _) = spec.position_grid();
    OBJECT_KINDS + 2 * side + 3 + OBJECT_KINDS
}

/// The width of the cells around the agent the encoder reads with `Spec::object_local`: the
/// 3 × 3 cells at the egocentric window's centre, each one-hot over the object ids.
pub const LOCAL_WIDTH: usize = 9 * NUM_OBJECTS;

/// The cells around the agent of the observations in `idx` (`spec.cells` gather indices each):
/// per observation, for each of the 3 × 3 cells row by row from the window's top left, the
/// index of its one-hot entry in [`LOCAL_WIDTH`] ([items × 9]).
pub(super) fn local_hot(spec: &Spec, idx: &[u32]) -> Vec<usize> {
    let (side, cols) = spec.position_grid();
    let (r0, c0) = (side / 2, cols / 2);
    let mut out = Vec::with_capacity(idx.len() / spec.cells * 9);
    for cells in idx.chunks_exact(spec.cells) {
        for (j, (dr, dc)) in (0..3)
            .flat_map(|dr| (0..3).map(move |dc| (dr, dc)))
            .enumerate()
        {
            let p = (r0 + dr - 1) * cols + (c0 + dc - 1);
            out.push(j * NUM_OBJECTS + cells[p] as usize % NUM_OBJECTS);
        }
    }
    out
}

/// [`local_hot`] as one-hot rows: [items, LOCAL_WIDTH] row-major.
fn local_inputs(spec: &Spec, idx: &[u32]) -> Vec<f32> {
    let hot = local_hot(spec, idx);
    let mut out = vec![0f32; hot.len() / 9 * LOCAL_WIDTH];
    for (o, hot) in out.chunks_exact_mut(LOCAL_WIDTH).zip(hot.chunks_exact(9)) {
        for &j in hot {
            o[j] = 1.0;
        }
    }
    out
}

/// The object features of the observations in `idx` (`spec.cells` gather indices each), one
/// object after another, observation after observation: [objects, width] row-major, and where
/// each observation's objects start (one more entry than observations, the last the total).
pub(super) fn object_features(spec: &Spec, idx: &[u32]) -> (Vec<f32>, Vec<usize>) {
    let (side, cols) = spec.position_grid();
    let half = (side / 2) as i64;
    let dx = object_width(spec);
    let scale = (2 * half).max(1) as f32;
    let (mut x, mut start) = (Vec::new(), vec![0]);
    let mut objs = Vec::new();
    for cells in idx.chunks_exact(spec.cells) {
        objects(cells, &mut objs);
        let at = x.len();
        x.resize(at + objs.len() * dx, 0.0);
        for (v, &(p, k)) in x[at..].chunks_exact_mut(dx).zip(&objs) {
            let (f, r) = ((p / cols) as i64 - half, (p % cols) as i64 - half);
            v[k] = 1.0;
            v[OBJECT_KINDS + (f + half) as usize] = 1.0;
            v[OBJECT_KINDS + side + (r + half) as usize] = 1.0;
            let s = &mut v[OBJECT_KINDS + 2 * side..];
            s[0] = f as f32 / half.max(1) as f32;
            s[1] = r as f32 / half.max(1) as f32;
            s[2] = (f.abs() + r.abs()) as f32 / scale;
            for (kq, d) in s[3..].iter_mut().enumerate() {
                let near = objs
                    .iter()
                    .filter(|&&(q, kk)| kk == kq && q != p)
                    .map(|&(q, _)| steps(spec, p, q))
                    .min();
                *d = near.map_or(1.0, |n| n as f32 / scale);
            }
        }
        start.push(start.last().copied().unwrap_or(0) + objs.len());
    }
    (x, start)
}

/// [`object_features`] padded to the most objects any observation has: [items × most, width]
/// row-major, the mask [items × most] (1 at an object), and `most` (at least 1).
fn object_inputs(spec: &Spec, idx: &[u32]) -> (Vec<f32>, Vec<f32>, usize) {
    let dx = object_width(spec);
    let (feats, start) = object_features(spec, idx);
    let items = start.len() - 1;
    let most = start
        .windows(2)
        .map(|w| w[1] - w[0])
        .max()
        .unwrap_or(0)
        .max(1);
    let (mut x, mut mask) = (vec![0f32; items * most * dx], vec![0f32; items * most]);
    for (i, w) in start.windows(2).enumerate() {
        let n = w[1] - w[0];
        x[i * most * dx..(i * most + n) * dx].copy_from_slice(&feats[w[0] * dx..w[1] * dx]);
        mask[i * most..i * most + n].fill(1.0);
    }
    (x, mask, most)
}

impl Params {
    /// The set encoder's part of the first layer ([rows, hidden]) as a candle graph on the
    /// weights `w` (`obj.*` in [`names`] order): `idx` holds one observation's gather indices
    /// per group, `group[j]` row j's group (None: a group per row), `extra` the rows' dense
    /// inputs. None without an encoder.
    pub(super) fn objects_graph(
        &self,
        w: &[Tensor],
        idx: &[u32],
        group: Option<&[usize]>,
        extra: &[f32],
    ) -> Result<Option<Tensor>> {
        let s = &self.spec;
        if s.objects == 0 {
            return Ok(None);
        }
        let dev = &Device::Cpu;
        let (items, rows, u, dx) = (
            idx.len() / s.cells,
            extra.len() / s.extra(),
            s.objects,
            object_width(s),
        );
        let wrong = || {
            AgentError::Invalid(format!(
                "the object encoder of this spec has {} weights, got {}",
                object_params(s),
                w.len()
            ))
        };
        let [b, wd, wp, wx, rest @ ..] = w else {
            return Err(wrong());
        };
        let (second, rest) = match (s.object_layers, rest) {
            (2, [b2, w2, rest @ ..]) => (Some((b2, w2)), rest),
            (2, _) => return Err(wrong()),
            _ => (None, rest),
        };
        let local = match (s.object_local, rest) {
            (true, [wl]) => Some(wl),
            (false, []) => None,
            _ => return Err(wrong()),
        };
        let (x, mask, most) = object_inputs(s, idx);
        let a = Tensor::from_vec(x, (items * most, dx), dev)?
            .matmul(wx)?
            .reshape((items, most, u))?;
        let mask = Tensor::from_vec(mask, (items, most, 1), dev)?;
        // The cells around the agent, per observation: [items, U].
        let around = match local {
            Some(wl) => Some(
                Tensor::from_vec(local_inputs(s, idx), (items, LOCAL_WIDTH), dev)?.matmul(wl)?,
            ),
            None => None,
        };
        let (a, mask, around) = match group {
            Some(g) => {
                let g = Tensor::from_vec(
                    g.iter().map(|&i| i as u32).collect::<Vec<_>>(),
                    g.len(),
                    dev,
                )?;
                (
                    a.index_select(&g, 0)?,
                    mask.index_select(&g, 0)?,
                    around.map(|t| t.index_select(&g, 0)).transpose()?,
                )
            }
            None => (a, mask, around),
        };
        if a.dim(0)? != rows {
            return Err(AgentError::Invalid(format!(
                "the object encoder got {} rows of objects for {rows} rows of dense inputs",
                a.dim(0)?
            )));
        }
        let d = Tensor::from_slice(extra, (rows, s.extra()), dev)?
            .matmul(wd)?
            .broadcast_add(b)?;
        let d = match around {
            Some(t) => (d + t)?,
            None => d,
        };
        let h = a.apply_op2(&d, AddRelu)?;
        let h = match second {
            Some((b2, w2)) => h
                .reshape((rows * most, u))?
                .matmul(w2)?
                .reshape((1, rows * most, u))?
                .apply_op2(&b2.reshape((1, u))?, AddRelu)?
                .reshape((rows, most, u))?,
            None => h,
        };
        let pooled = h.apply_op2(&mask.reshape((rows, most))?, MaskedPool)?;
        Ok(Some(pooled.matmul(wp)?))
    }

    /// The backward pass of [`Params::add_objects`]: from dL/dpre per row (`d_pre`, [rows,
    /// hidden]) the gradients of `obj.*`, written into `grads` ([`names`] order), by candle's
    /// autograd through [`Params::objects_graph`] on copies of the weights as variables.
    /// Nothing without an encoder. (The tests' hand path; the learner keeps its graph.)
    #[cfg(test)]
    pub(crate) fn object_grads(
        &self,
        idx: &[u32],
        group: Option<&[usize]>,
        extra: &[f32],
        d_pre: &[f32],
        grads: &mut [Vec<f32>],
    ) -> Result<()> {
        if self.spec.objects == 0 {
            return Ok(());
        }
        let at = OBJ_NAMES.start;
        let vars = self.tensors[at..at + object_params(&self.spec)]
            .iter()
            .map(Var::from_tensor)
            .collect::<candle_core::Result<Vec<_>>>()?;
        let w: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let out = self
            .objects_graph(&w, idx, group, extra)?
            .expect("an encoder");
        object_grads_into(&out, &w, d_pre, &mut grads[at..at + w.len()])
    }

    /// The set encoder's part of the first layer in [`Params::forward`]'s graph (its cells
    /// and dense inputs as tensors). None without an encoder.
    pub(crate) fn objects_forward(&self, cells: &Tensor, extra: &Tensor) -> Result<Option<Tensor>> {
        if self.spec.objects == 0 {
            return Ok(None);
        }
        let at = OBJ_NAMES.start;
        let (idx, extra) = (
            cells.flatten_all()?.to_vec1::<u32>()?,
            extra.flatten_all()?.to_vec1::<f32>()?,
        );
        self.objects_graph(
            &self.tensors[at..at + object_params(&self.spec)],
            &idx,
            None,
            &extra,
        )
    }
}

/// The gradients of Σ(out ⊙ d_pre) for the weights `w` into `grads` (one each), by candle's
/// autograd; a weight off `out`'s graph (not a variable) is an error.
#[cfg(test)]
fn object_grads_into(
    out: &Tensor,
    w: &[Tensor],
    d_pre: &[f32],
    grads: &mut [Vec<f32>],
) -> Result<()> {
    let d = Tensor::from_slice(d_pre, out.shape(), &Device::Cpu)?;
    let store = (out * d)?.sum_all()?.backward()?;
    for (t, g) in w.iter().zip(grads) {
        let dt = store.get(t).ok_or_else(|| {
            AgentError::Invalid(
                "the object encoder's weights are not on the graph: only variables get gradients"
                    .into(),
            )
        })?;
        with_values(dt, |v| {
            g.clear();
            g.extend_from_slice(v);
        })?;
    }
    Ok(())
}

type Dims3 = (usize, usize, usize);

/// A fused op's inputs: a contiguous [N, K, U] tensor and a contiguous 2-d one whose shape
/// `second` gives from the first's.
fn fused_inputs<'a>(
    op: &str,
    (s1, l1): (&'a CpuStorage, &Layout),
    (s2, l2): (&'a CpuStorage, &Layout),
    second: fn(Dims3) -> (usize, usize),
) -> candle_core::Result<(&'a [f32], &'a [f32], Dims3)> {
    let dims = l1.shape().dims3()?;
    if l2.shape().dims2()? != second(dims) {
        return Err(candle_core::Error::Msg(format!(
            "{op}: inputs {:?} and {:?}",
            l1.shape(),
            l2.shape()
        )));
    }
    Ok((contiguous::<f32>(s1, l1)?, contiguous::<f32>(s2, l2)?, dims))
}

/// out[n, k] = ReLU(a[n, k] + d[n]) for a [N, K, U] and d [N, U], with its backward: candle's
/// broadcast add and ReLU, and their backward (the ReLU's mask, a product and a sum over the
/// middle dimension), are several passes each over the encoder's largest tensors.
struct AddRelu;

impl CustomOp2 for AddRelu {
    fn name(&self) -> &'static str {
        "add-relu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (a, d, (n, k, u)) = fused_inputs(self.name(), (s1, l1), (s2, l2), |(n, _, u)| (n, u))?;
        let mut out = vec![0f32; n * k * u];
        for (i, (o, a)) in out
            .chunks_exact_mut(k * u)
            .zip(a.chunks_exact(k * u))
            .enumerate()
        {
            let d = &d[i * u..(i + 1) * u];
            for (o, a) in o.chunks_exact_mut(u).zip(a.chunks_exact(u)) {
                for ((o, &a), &d) in o.iter_mut().zip(a).zip(d) {
                    *o = (a + d).max(0.0);
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((n, k, u))))
    }

    fn bwd(
        &self,
        a: &Tensor,
        d: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (n, k, u) = a.dims3()?;
        let (out, g) = (
            res.flatten_all()?.to_vec1::<f32>()?,
            grad.contiguous()?.flatten_all()?.to_vec1::<f32>()?,
        );
        let mut ga = vec![0f32; n * k * u];
        let mut gd = vec![0f32; n * u];
        for (((ga, out), g), gd) in ga
            .chunks_exact_mut(k * u)
            .zip(out.chunks_exact(k * u))
            .zip(g.chunks_exact(k * u))
            .zip(gd.chunks_exact_mut(u))
        {
            for ((ga, out), g) in ga
                .chunks_exact_mut(u)
                .zip(out.chunks_exact(u))
                .zip(g.chunks_exact(u))
            {
                for (((ga, &o), &g), gd) in ga.iter_mut().zip(out).zip(g).zip(gd.iter_mut()) {
                    if o > 0.0 {
                        *ga = g;
                        *gd += g;
                    }
                }
            }
        }
        Ok((
            Some(Tensor::from_vec(ga, (n, k, u), a.device())?),
            Some(Tensor::from_vec(gd, (n, u), d.device())?),
        ))
    }
}

/// out[r] = [max over r's objects of h[r, o]; their mean] for h [rows, most, U] and the mask
/// [rows, most] (1 at an object, 0 at padding); 0 for a row without objects. The gradient of
/// a max goes to the first object holding it. candle's max and sum over a middle dimension,
/// the mask's product and the division cost more than the rest of the encoder's elementwise
/// work together (`perf` on a bus learner).
struct MaskedPool;

impl CustomOp2 for MaskedPool {
    fn name(&self) -> &'static str {
        "masked-pool"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (h, mask, (rows, most, u)) =
            fused_inputs(self.name(), (s1, l1), (s2, l2), |(rows, most, _)| {
                (rows, most)
            })?;
        let mut out = vec![0f32; rows * 2 * u];
        for ((o, h), mask) in out
            .chunks_exact_mut(2 * u)
            .zip(h.chunks_exact(most * u))
            .zip(mask.chunks_exact(most))
        {
            let (max, mean) = o.split_at_mut(u);
            let mut n = 0usize;
            for (v, _) in h.chunks_exact(u).zip(mask).filter(|(_, &m)| m != 0.0) {
                for ((m, s), &x) in max.iter_mut().zip(mean.iter_mut()).zip(v) {
                    *m = if n == 0 { x } else { m.max(x) };
                    *s += x;
                }
                n += 1;
            }
            let inv = 1.0 / n.max(1) as f32;
            mean.iter_mut().for_each(|s| *s *= inv);
        }
        Ok((CpuStorage::F32(out), Shape::from((rows, 2 * u))))
    }

    fn bwd(
        &self,
        h: &Tensor,
        mask: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (rows, most, u) = h.dims3()?;
        let hv = h.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let (mask, out, g) = (
            mask.flatten_all()?.to_vec1::<f32>()?,
            res.flatten_all()?.to_vec1::<f32>()?,
            grad.contiguous()?.flatten_all()?.to_vec1::<f32>()?,
        );
        let mut gh = vec![0f32; rows * most * u];
        let mut taken = vec![false; u];
        for r in 0..rows {
            let objects: Vec<usize> = (0..most).filter(|&o| mask[r * most + o] != 0.0).collect();
            if objects.is_empty() {
                continue;
            }
            let (max, g) = (
                &out[r * 2 * u..r * 2 * u + u],
                &g[r * 2 * u..(r + 1) * 2 * u],
            );
            let (g_max, g_mean) = g.split_at(u);
            let per = 1.0 / objects.len() as f32;
            taken.fill(false);
            for &o in &objects {
                let at = (r * most + o) * u;
                for k in 0..u {
                    let mut x = g_mean[k] * per;
                    if !taken[k] && hv[at + k] == max[k] {
                        taken[k] = true;
                        x += g_max[k];
                    }
                    gh[at + k] = x;
                }
            }
        }
        Ok((
            Some(Tensor::from_vec(gh, (rows, most, u), h.device())?),
            None,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sim::{Domain, EnvConfig, Task};

    /// An object's features: its kind, its place from the agent, and the steps to the nearest
    /// object of each kind, which move when another object moves.
    #[test]
    fn an_objects_features_hold_its_place_and_the_nearest_of_each_kind() {
        let config = EnvConfig::new(Task::parse(Domain::Crafting, "wood").unwrap());
        let spec = Spec::new(&config, 2, 3, 8)
            .unwrap()
            .with_view(crate::spec::View::Egocentric)
            .with_objects(4);
        let (side, _) = spec.position_grid();
        let half = side / 2;
        let at = |f: i64, r: i64| ((f + half as i64) as usize) * side + (r + half as i64) as usize;
        let layout = |objs: &[(usize, u32)]| -> Vec<u32> {
            let mut v: Vec<u32> = (0..spec.cells)
                .map(|p| (p * NUM_OBJECTS + 1) as u32)
                .collect();
            for &(p, o) in objs {
                v[p] = (p * NUM_OBJECTS) as u32 + o;
            }
            v
        };
        // A tree (4) two ahead, a workbench (8) two ahead and three to the right.
        let (x, mask, most) = object_inputs(&spec, &layout(&[(at(2, 0), 4), (at(2, 3), 8)]));
        assert_eq!((most, mask), (2, vec![1.0, 1.0]));
        let dx = object_width(&spec);
        let tree = &x[..dx];
        let scale = (2 * half) as f32;
        assert_eq!(tree[0], 1.0, "kind: the first object kind");
        assert_eq!(
            (
                tree[OBJECT_KINDS + half + 2],
                tree[OBJECT_KINDS + side + half]
            ),
            (1.0, 1.0),
            "two ahead, straight on"
        );
        let s = &tree[OBJECT_KINDS + 2 * side..];
        assert_eq!(s[2], 2.0 / scale, "two steps from the agent");
        assert_eq!(
            s[3 + 4],
            3.0 / scale,
            "its nearest workbench three steps away"
        );
        assert_eq!(s[3], 1.0, "no other tree");
        // The tree's steps to its nearest workbench, wherever it lies among the objects.
        let to_workbench = |objs: &[(usize, u32)]| {
            let (x, _, _) = object_inputs(&spec, &layout(objs));
            let tree = x.chunks_exact(dx).find(|v| v[0] == 1.0).expect("the tree");
            tree[OBJECT_KINDS + 2 * side + 3 + 4]
        };
        assert_eq!(
            to_workbench(&[(at(2, 0), 4), (at(-1, 0), 8)]),
            3.0 / scale,
            "the workbench behind is three steps from it too"
        );
        assert_eq!(
            to_workbench(&[(at(2, 0), 4), (at(2, 1), 8), (at(-1, 0), 8)]),
            1.0 / scale,
            "the nearest of two"
        );
        // The cells around the agent: a wall (2) one ahead, the agent (3) at the centre, empty
        // cells (1) elsewhere, whatever lies further.
        let local = local_inputs(
            &spec,
            &layout(&[(at(1, 0), 2), (at(0, 0), 3), (at(2, 0), 4)]),
        );
        let hot: Vec<(usize, usize)> = local
            .iter()
            .enumerate()
            .filter(|(_, &v)| v == 1.0)
            .map(|(i, _)| (i / NUM_OBJECTS, i % NUM_OBJECTS))
            .collect();
        assert_eq!(
            hot,
            vec![
                (0, 1),
                (1, 1),
                (2, 1),
                (3, 1),
                (4, 3),
                (5, 1),
                (6, 1),
                (7, 2),
                (8, 1)
            ]
        );
    }

    /// The fused ops against candle's own composition of them, values and gradients, on
    /// inputs without ties: rows with several objects, one, and none.
    #[test]
    fn the_fused_add_relu_and_masked_pool_match_candles_composition() {
        let mut rng = sim::Rng::new(3);
        let (rows, most, u) = (4, 3, 5);
        let mut r = |n: usize| -> Vec<f32> {
            (0..n)
                .map(|_| (rng.unit_f64() * 2.0 - 1.0) as f32)
                .collect()
        };
        let dev = &Device::Cpu;
        let (a, d, g) = (
            Var::from_vec(r(rows * most * u), (rows, most, u), dev).unwrap(),
            Var::from_vec(r(rows * u), (rows, u), dev).unwrap(),
            r(rows * 2 * u),
        );
        let mask: Vec<f32> = vec![1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0];
        let g = Tensor::from_vec(g, (rows, 2 * u), dev).unwrap();
        let mask_t = Tensor::from_vec(mask.clone(), (rows, most), dev).unwrap();
        let fused = a
            .as_tensor()
            .apply_op2(d.as_tensor(), AddRelu)
            .unwrap()
            .apply_op2(&mask_t, MaskedPool)
            .unwrap();
        let h = a
            .as_tensor()
            .broadcast_add(&d.as_tensor().unsqueeze(1).unwrap())
            .unwrap()
            .relu()
            .unwrap();
        let m3 = mask_t.unsqueeze(2).unwrap();
        let h = h.broadcast_mul(&m3).unwrap();
        let count = m3.sum(1).unwrap().clamp(1f32, f32::MAX).unwrap();
        let plain = Tensor::cat(
            &[
                &h.max(1).unwrap(),
                &h.sum(1).unwrap().broadcast_div(&count).unwrap(),
            ],
            1,
        )
        .unwrap();
        let values = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (j, (x, y)) in values(&fused).iter().zip(&values(&plain)).enumerate() {
            assert!((x - y).abs() <= 1e-6, "pooled [{j}]: fused {x}, candle {y}");
        }
        assert!(
            values(&fused)[4 * u..6 * u].iter().all(|&x| x == 0.0),
            "a row without objects pools to 0"
        );
        let (sf, sp) = (
            (&fused * &g)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap(),
            (&plain * &g)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap(),
        );
        for (name, v) in [("a", &a), ("d", &d)] {
            let (x, y) = (
                values(sf.get(v.as_tensor()).unwrap()),
                values(sp.get(v.as_tensor()).unwrap()),
            );
            for (j, (x, y)) in x.iter().zip(&y).enumerate() {
                assert!(
                    (x - y).abs() <= 1e-6,
                    "d/d {name}[{j}]: fused {x}, candle {y}"
                );
            }
        }
    }
}
