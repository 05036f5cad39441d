// `NET=objects`: a set encoder over the observation's objects, in place of the per-position
// encodings of the skills' network, fitted by the same regression. Does a network that values
// each object on its own, then pools, hold the pairs' look-ahead where the per-position one
// stops (about 0.6–0.7 of the oracle's)?
//
// Each object (ids 4–9) of the egocentric window is one row of features: its kind (one-hot),
// its place seen from the agent (one-hot ahead/behind and right/left, and the offsets scaled),
// and the steps from it to the nearest object of each kind. One MLP, shared by every object,
// reads those features with the context (the dense inputs of the skills' network — sector
// counts, flags, sketch, task, the chain's slots — plus the agent's cell on the grid and the
// 3 × 3 cells around it in its frame), so that an object's features can depend on the chain:
//   h_o = ReLU(W2 ReLU(Wx x_o + Wc c + b1) + b2)
// then max and mean over the objects, and a dueling head reads [max; mean; c]:
//   Q = V + A − mean(A),  V, A from ReLU(W3 [max; mean; c] + b3).
// candle's autograd gives the gradients, and a plain Adam steps the variables.
use agent::eval::ChainValues;
use agent::spec::{CONTEXT_KINDS, NUM_ACTIONS, NUM_OBJECTS, SECTOR_IDS};
use agent::{Chain, Spec};
use candle_core::{DType, Device, Tensor, Var, D};
use sim::Rng;

pub struct ObjectNet {
    spec: Spec,
    side: usize,
    /// Whether an object's features hold the steps to the nearest object of each kind (false:
    /// those inputs stay 1, an ablation).
    nearest: bool,
    /// Layers of the per-object MLP: 2, or 1 (OBJ_LAYERS=1: the objects' first layer, which
    /// reads the chain, is pooled directly; w2 and b2 stay unused).
    layers: usize,
    vars: Vec<Var>,
    adam: Vec<(Tensor, Tensor)>,
    step: i32,
}

/// Per-object features: kind one-hot, ahead/right one-hot over the window, three scaled
/// offsets, the steps to the nearest object of each kind.
fn object_width(side: usize) -> usize {
    CONTEXT_KINDS + 2 * side + 3 + CONTEXT_KINDS
}

impl ObjectNet {
    pub fn new(spec: Spec, hidden: usize, nearest: bool, layers: usize, seed: u64) -> ObjectNet {
        let (side, _) = spec.position_grid();
        let dx = object_width(side);
        let dc = context_width(&spec);
        let mut rng = Rng::new(seed ^ 0x0b_1ec7);
        let mut uniform = |rows: usize, cols: usize, fan_in: usize| {
            let bound = 1.0 / (fan_in as f64).sqrt();
            let v: Vec<f32> = (0..rows * cols).map(|_| ((rng.unit_f64() * 2.0 - 1.0) * bound) as f32).collect();
            Var::from_tensor(&Tensor::from_vec(v, (rows, cols), &Device::Cpu).unwrap()).unwrap()
        };
        let head_in = 2 * hidden + dc;
        let vars = vec![
            uniform(dx, hidden, dx + dc),                 // wx
            uniform(dc, hidden, dx + dc),                 // wc
            uniform(1, hidden, dx + dc),                  // b1
            uniform(hidden, hidden, hidden),              // w2
            uniform(1, hidden, hidden),                   // b2
            uniform(head_in, 2 * hidden, head_in),        // w3
            uniform(1, 2 * hidden, head_in),              // b3
            uniform(2 * hidden, 1, 2 * hidden),           // value
            uniform(2 * hidden, NUM_ACTIONS, 2 * hidden), // advantages
        ];
        let adam = vars.iter().map(|v| (v.zeros_like().unwrap(), v.zeros_like().unwrap())).collect();
        ObjectNet { spec, side, nearest, layers, vars, adam, step: 0 }
    }

    /// A copy of the network's weights as they are now (a target network for TD).
    pub fn snapshot(&self) -> ObjectNet {
        let vars = self.vars.iter().map(|v| Var::from_tensor(&v.as_tensor().copy().unwrap()).unwrap()).collect();
        ObjectNet { spec: self.spec, side: self.side, nearest: self.nearest, layers: self.layers, vars, adam: Vec::new(), step: 0 }
    }

    pub fn parameters(&self) -> usize {
        self.vars.iter().map(|v| v.elem_count()).sum()
    }

    /// The batch's objects [rows, K, object_width] (zeros past a row's objects), their mask
    /// [rows, K] and the context [rows, context_width].
    fn inputs(&self, items: &[(&[u8], Chain)]) -> (Tensor, Tensor, Tensor) {
        let (side, dx, dc) = (self.side, object_width(self.side), context_width(&self.spec));
        let half = (side / 2) as i64;
        let (mut rows_objs, mut ctx) = (Vec::with_capacity(items.len()), Vec::with_capacity(items.len() * dc));
        let (mut idx, mut extra) = (Vec::new(), Vec::new());
        for (obs, chain) in items {
            idx.clear();
            extra.clear();
            self.spec.encode(obs, chain, &mut idx, &mut extra);
            // (ahead, right, kind) of each object in the window.
            let objs: Vec<(i64, i64, usize)> = idx
                .iter()
                .enumerate()
                .filter_map(|(p, &g)| {
                    let o = g as usize % NUM_OBJECTS;
                    SECTOR_IDS.contains(&o).then(|| ((p / side) as i64 - half, (p % side) as i64 - half, o - SECTOR_IDS.start))
                })
                .collect();
            let mut feats = Vec::with_capacity(objs.len() * dx);
            for &(f, r, k) in &objs {
                let at = feats.len();
                feats.resize(at + dx, 0.0f32);
                let x = &mut feats[at..];
                x[k] = 1.0;
                x[CONTEXT_KINDS + (f + half) as usize] = 1.0;
                x[CONTEXT_KINDS + side + (r + half) as usize] = 1.0;
                let s = &mut x[CONTEXT_KINDS + 2 * side..];
                s[0] = f as f32 / half as f32;
                s[1] = r as f32 / half as f32;
                s[2] = (f.abs() + r.abs()) as f32 / (2 * half) as f32;
                if self.nearest {
                    for (kq, d) in s[3..].iter_mut().enumerate() {
                        let near = objs.iter().filter(|&&(g, h, kk)| kk == kq && (g, h) != (f, r)).map(|&(g, h, _)| (g - f).abs() + (h - r).abs()).min();
                        *d = near.map_or(1.0, |n| n as f32 / (2 * half) as f32);
                    }
                } else {
                    s[3..].fill(1.0);
                }
            }
            rows_objs.push((objs.len(), feats));
            // The context: the dense inputs, the agent's cell (one-hot x, y), the 3 × 3 around it.
            ctx.extend_from_slice(&extra);
            let (w, h) = (self.spec.width, self.spec.height);
            let at = obs[..w * h].iter().position(|&b| b == sim::OBS_AGENT).unwrap_or(0);
            let mut agent = vec![0f32; w + h];
            agent[at % w] = 1.0;
            agent[w + at / w] = 1.0;
            ctx.extend_from_slice(&agent);
            let mut local = vec![0f32; 9 * NUM_OBJECTS];
            for (j, (df, dr)) in (-1i64..=1).flat_map(|a| (-1i64..=1).map(move |b| (a, b))).enumerate() {
                let p = ((df + half) as usize) * side + (dr + half) as usize;
                local[j * NUM_OBJECTS + idx[p] as usize % NUM_OBJECTS] = 1.0;
            }
            ctx.extend_from_slice(&local);
        }
        let k = rows_objs.iter().map(|(n, _)| *n).max().unwrap_or(0).max(1);
        let n = items.len();
        let (mut x, mut mask) = (vec![0f32; n * k * dx], vec![0f32; n * k]);
        for (i, (count, feats)) in rows_objs.iter().enumerate() {
            x[i * k * dx..i * k * dx + feats.len()].copy_from_slice(feats);
            mask[i * k..i * k + count].fill(1.0);
        }
        let dev = &Device::Cpu;
        (Tensor::from_vec(x, (n, k, dx), dev).unwrap(), Tensor::from_vec(mask, (n, k), dev).unwrap(), Tensor::from_vec(ctx, (n, dc), dev).unwrap())
    }

    fn forward(&self, items: &[(&[u8], Chain)]) -> candle_core::Result<Tensor> {
        let (x, mask, c) = self.inputs(items);
        let v = &self.vars;
        let (n, k, dx) = x.dims3()?;
        let hidden = v[1].dim(1)?;
        let per_obj = x.reshape((n * k, dx))?.matmul(v[0].as_tensor())?.reshape((n, k, hidden))?;
        let from_c = c.matmul(v[1].as_tensor())?.broadcast_add(v[2].as_tensor())?.unsqueeze(1)?;
        let h1 = per_obj.broadcast_add(&from_c)?.relu()?;
        let h2 = if self.layers == 1 { h1 } else { h1.reshape((n * k, hidden))?.matmul(v[3].as_tensor())?.broadcast_add(v[4].as_tensor())?.relu()?.reshape((n, k, hidden))? };
        // Padding reads as 0 under the ReLU's outputs (all ≥ 0), so the max is the objects'.
        let masked = h2.broadcast_mul(&mask.unsqueeze(2)?)?;
        let pooled_max = masked.max(1)?;
        let count = mask.sum_keepdim(1)?.clamp(1.0, f64::MAX)?;
        let pooled_mean = masked.sum(1)?.broadcast_div(&count)?;
        let head = Tensor::cat(&[&pooled_max, &pooled_mean, &c], 1)?.matmul(v[5].as_tensor())?.broadcast_add(v[6].as_tensor())?.relu()?;
        let value = head.matmul(v[7].as_tensor())?;
        let adv = head.matmul(v[8].as_tensor())?;
        adv.broadcast_sub(&adv.mean_keepdim(D::Minus1)?)?.broadcast_add(&value)
    }

    /// One Adam step on the mean squared error against `targets` (NUM_ACTIONS a row); returns
    /// the error.
    pub fn regress(&mut self, items: &[(&[u8], Chain)], targets: &[f32], lr: f64) -> f64 {
        let q = self.forward(items).unwrap();
        let y = Tensor::from_slice(targets, q.shape(), &Device::Cpu).unwrap();
        let loss = (&q - &y).unwrap().sqr().unwrap().mean_all().unwrap();
        let grads = loss.backward().unwrap();
        self.step += 1;
        let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8);
        let (c1, c2) = (1.0 - b1.powi(self.step), 1.0 - b2.powi(self.step));
        for (var, (m, s)) in self.vars.iter().zip(self.adam.iter_mut()) {
            // Detached: the gradients carry their graph, and moments built on it would keep
            // every step's graph alive.
            // (w2 and b2 are off the graph with one layer.)
            let Some(g) = grads.get(var.as_tensor()) else { continue };
            let g = g.detach();
            *m = ((&*m * b1).unwrap() + (&g * (1.0 - b1)).unwrap()).unwrap().detach();
            *s = ((&*s * b2).unwrap() + (g.sqr().unwrap() * (1.0 - b2)).unwrap()).unwrap().detach();
            let step = ((&*m / c1).unwrap() / ((&*s / c2).unwrap().sqrt().unwrap() + eps).unwrap()).unwrap();
            var.set(&(var.as_tensor().detach() - (step * lr).unwrap()).unwrap()).unwrap();
        }
        loss.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
    }
}

/// The context's width: the skills' network's dense inputs, the agent's x and y one-hot, and
/// the 3 × 3 cells around it one-hot.
fn context_width(spec: &Spec) -> usize {
    spec.extra() + spec.width + spec.height + 9 * NUM_OBJECTS
}

impl ChainValues for ObjectNet {
    fn max_order(&self) -> usize {
        self.spec.max_order
    }

    fn q_values(&self, items: &[(&[u8], Chain)]) -> agent::Result<Vec<f32>> {
        let q = self.forward(items).map_err(|e| agent::AgentError::Invalid(e.to_string()))?;
        q.flatten_all().and_then(|t| t.to_vec1::<f32>()).map_err(|e| agent::AgentError::Invalid(e.to_string()))
    }
}
