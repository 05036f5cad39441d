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
//! 0.65 of the look-ahead where a set encoder held 0.94 (README, "A set encoder over the objects").
//!
//! Cost: Wx x_o once per observation, Wd d once per row, then objects × units additions and a
//! max per row: a few ten thousand operations a row besides the two small products. The graph is
//! candle's, so its gradients are candle autograd's ([`Params::object_grads`]).

use candle_core::Tensor;

use super::context::{objects, steps};
use super::*;

/// The width of an object's features on the view `spec`: kind, ahead and right one-hot, three
/// scaled offsets, the steps to the nearest object of each kind.
pub fn object_width(spec: &Spec) -> usize {
    let (side, _) = spec.position_grid();
    CONTEXT_KINDS + 2 * side + 3 + CONTEXT_KINDS
}

/// The object features of the observations in `idx` (`spec.cells` gather indices each), padded
/// to the most objects any has: [items × most, width] row-major, the mask [items × most] (1 at
/// an object), and `most` (at least 1).
fn object_inputs(spec: &Spec, idx: &[u32]) -> (Vec<f32>, Vec<f32>, usize) {
    let (side, cols) = spec.position_grid();
    let half = (side / 2) as i64;
    let dx = object_width(spec);
    let mut per_item = Vec::with_capacity(idx.len() / spec.cells);
    let mut objs = Vec::new();
    for cells in idx.chunks_exact(spec.cells) {
        objects(cells, &mut objs);
        per_item.push(objs.clone());
    }
    let most = per_item.iter().map(Vec::len).max().unwrap_or(0).max(1);
    let (mut x, mut mask) = (vec![0f32; per_item.len() * most * dx], vec![0f32; per_item.len() * most]);
    let scale = (2 * half).max(1) as f32;
    for (i, objs) in per_item.iter().enumerate() {
        for (j, &(p, k)) in objs.iter().enumerate() {
            mask[i * most + j] = 1.0;
            let v = &mut x[(i * most + j) * dx..(i * most + j + 1) * dx];
            let (f, r) = ((p / cols) as i64 - half, (p % cols) as i64 - half);
            v[k] = 1.0;
            v[CONTEXT_KINDS + (f + half) as usize] = 1.0;
            v[CONTEXT_KINDS + side + (r + half) as usize] = 1.0;
            let s = &mut v[CONTEXT_KINDS + 2 * side..];
            s[0] = f as f32 / half.max(1) as f32;
            s[1] = r as f32 / half.max(1) as f32;
            s[2] = (f.abs() + r.abs()) as f32 / scale;
            for (kq, d) in s[3..].iter_mut().enumerate() {
                let near = objs.iter().filter(|&&(q, kk)| kk == kq && q != p).map(|&(q, _)| steps(spec, p, q)).min();
                *d = near.map_or(1.0, |n| n as f32 / scale);
            }
        }
    }
    (x, mask, most)
}

impl Params {
    /// Where the set encoder's parameters start in [`names`] order.
    fn objects_at(&self) -> usize {
        objects_at(&self.spec)
    }

    /// The set encoder's part of the first layer ([rows, hidden]) as a candle graph on the
    /// weights `w` (`obj.*` in [`names`] order): `idx` holds one observation's gather indices
    /// per group, `group[j]` row j's group (None: a group per row), `extra` the rows' dense
    /// inputs. None without an encoder.
    fn objects_graph(&self, w: &[Tensor], idx: &[u32], group: Option<&[usize]>, extra: &[f32]) -> Result<Option<Tensor>> {
        let s = &self.spec;
        if s.objects == 0 {
            return Ok(None);
        }
        let dev = &Device::Cpu;
        let (items, rows, u, dx) = (idx.len() / s.cells, extra.len() / s.extra(), s.objects, object_width(s));
        let (b, wd, wp, wx, second) = match w {
            [b, wd, wp, wx] => (b, wd, wp, wx, None),
            [b, wd, wp, wx, b2, w2] => (b, wd, wp, wx, Some((b2, w2))),
            _ => return Err(AgentError::Invalid(format!("the object encoder has 4 or 6 weights, got {}", w.len()))),
        };
        let (x, mask, most) = object_inputs(s, idx);
        let a = Tensor::from_vec(x, (items * most, dx), dev)?.matmul(wx)?.reshape((items, most, u))?;
        let mask = Tensor::from_vec(mask, (items, most, 1), dev)?;
        let (a, mask) = match group {
            Some(g) => {
                let g = Tensor::from_vec(g.iter().map(|&i| i as u32).collect::<Vec<_>>(), g.len(), dev)?;
                (a.index_select(&g, 0)?, mask.index_select(&g, 0)?)
            }
            None => (a, mask),
        };
        if a.dim(0)? != rows {
            return Err(AgentError::Invalid(format!("the object encoder got {} rows of objects for {rows} rows of dense inputs", a.dim(0)?)));
        }
        let d = Tensor::from_slice(extra, (rows, s.extra()), dev)?.matmul(wd)?.broadcast_add(b)?;
        // Padding reads as 0 after the mask, below or at every object's ReLU output, so the max
        // is the objects' (0 for a row without objects).
        let h = a.broadcast_add(&d.unsqueeze(1)?)?.relu()?;
        let h = match second {
            Some((b2, w2)) => h.reshape((rows * most, u))?.matmul(w2)?.broadcast_add(b2)?.relu()?.reshape((rows, most, u))?,
            None => h,
        };
        let h = h.broadcast_mul(&mask)?;
        let count = mask.sum(1)?.clamp(1f32, f32::MAX)?;
        let pooled = Tensor::cat(&[&h.max(1)?, &h.sum(1)?.broadcast_div(&count)?], 1)?;
        Ok(Some(pooled.matmul(wp)?))
    }

    /// Adds the set encoder's part of the first layer to `pre` ([rows, hidden]; arguments as
    /// [`Params::objects_graph`]'s), and returns it as the graph it came from: on a learner's
    /// online weights (candle variables) [`Params::object_grads_of`] takes its gradients from
    /// there. None without an encoder.
    pub(crate) fn add_objects(&self, idx: &[u32], group: Option<&[usize]>, extra: &[f32], pre: &mut [f32]) -> Result<Option<Tensor>> {
        if self.spec.objects == 0 {
            return Ok(None);
        }
        let at = self.objects_at();
        let out = self.objects_graph(&self.tensors[at..at + object_params(&self.spec)], idx, group, extra)?;
        if let Some(t) = &out {
            with_values(t, |v| {
                for (p, &x) in pre.iter_mut().zip(v) {
                    *p += x;
                }
            })?;
        }
        Ok(out)
    }

    /// The backward pass of [`Params::add_objects`]: from dL/dpre per row (`d_pre`, [rows,
    /// hidden]) the gradients of `obj.*`, written into `grads` ([`names`] order), by candle's
    /// autograd through [`Params::objects_graph`] on copies of the weights as variables.
    /// Nothing without an encoder. (The tests' hand path; the learner keeps its graph.)
    #[cfg(test)]
    pub(crate) fn object_grads(&self, idx: &[u32], group: Option<&[usize]>, extra: &[f32], d_pre: &[f32], grads: &mut [Vec<f32>]) -> Result<()> {
        if self.spec.objects == 0 {
            return Ok(());
        }
        let at = self.objects_at();
        let vars = self.tensors[at..at + object_params(&self.spec)].iter().map(Var::from_tensor).collect::<candle_core::Result<Vec<_>>>()?;
        let w: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let out = self.objects_graph(&w, idx, group, extra)?.expect("an encoder");
        object_grads_into(&out, &w, d_pre, &mut grads[at..at + w.len()])
    }

    /// As [`Params::object_grads`], through `out`, the graph [`Params::add_objects`] returned
    /// for these weights, which must be candle variables (a learner's online weights).
    pub(crate) fn object_grads_of(&self, out: &Tensor, d_pre: &[f32], grads: &mut [Vec<f32>]) -> Result<()> {
        let (at, n) = (self.objects_at(), object_params(&self.spec));
        object_grads_into(out, &self.tensors[at..at + n], d_pre, &mut grads[at..at + n])
    }

    /// The set encoder's part of the first layer in [`Params::forward`]'s graph (its cells
    /// and dense inputs as tensors). None without an encoder.
    pub(crate) fn objects_forward(&self, cells: &Tensor, extra: &Tensor) -> Result<Option<Tensor>> {
        if self.spec.objects == 0 {
            return Ok(None);
        }
        let at = self.objects_at();
        let (idx, extra) = (cells.flatten_all()?.to_vec1::<u32>()?, extra.flatten_all()?.to_vec1::<f32>()?);
        self.objects_graph(&self.tensors[at..at + object_params(&self.spec)], &idx, None, &extra)
    }
}

/// The gradients of Σ(out ⊙ d_pre) for the weights `w` into `grads` (one each), by candle's
/// autograd; a weight off `out`'s graph (not a variable) is an error.
fn object_grads_into(out: &Tensor, w: &[Tensor], d_pre: &[f32], grads: &mut [Vec<f32>]) -> Result<()> {
    let d = Tensor::from_slice(d_pre, out.shape(), &Device::Cpu)?;
    let store = (out * d)?.sum_all()?.backward()?;
    for (t, g) in w.iter().zip(grads) {
        let dt = store.get(t).ok_or_else(|| AgentError::Invalid("the object encoder's weights are not on the graph: only variables get gradients".into()))?;
        with_values(dt, |v| {
            g.clear();
            g.extend_from_slice(v);
        })?;
    }
    Ok(())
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
        let spec = Spec::new(&config, 2, 3, 8).unwrap().with_view(crate::spec::View::Egocentric).with_objects(4);
        let (side, _) = spec.position_grid();
        let half = side / 2;
        let at = |f: i64, r: i64| ((f + half as i64) as usize) * side + (r + half as i64) as usize;
        let layout = |objs: &[(usize, u32)]| -> Vec<u32> {
            let mut v: Vec<u32> = (0..spec.cells).map(|p| (p * NUM_OBJECTS + 1) as u32).collect();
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
        assert_eq!((tree[CONTEXT_KINDS + half + 2], tree[CONTEXT_KINDS + side + half]), (1.0, 1.0), "two ahead, straight on");
        let s = &tree[CONTEXT_KINDS + 2 * side..];
        assert_eq!(s[2], 2.0 / scale, "two steps from the agent");
        assert_eq!(s[3 + 4], 3.0 / scale, "its nearest workbench three steps away");
        assert_eq!(s[3], 1.0, "no other tree");
        // The tree's steps to its nearest workbench, wherever it lies among the objects.
        let to_workbench = |objs: &[(usize, u32)]| {
            let (x, _, _) = object_inputs(&spec, &layout(objs));
            let tree = x.chunks_exact(dx).find(|v| v[0] == 1.0).expect("the tree");
            tree[CONTEXT_KINDS + 2 * side + 3 + 4]
        };
        assert_eq!(to_workbench(&[(at(2, 0), 4), (at(-1, 0), 8)]), 3.0 / scale, "the workbench behind is three steps from it too");
        assert_eq!(to_workbench(&[(at(2, 0), 4), (at(2, 1), 8), (at(-1, 0), 8)]), 1.0 / scale, "the nearest of two");
    }
}
