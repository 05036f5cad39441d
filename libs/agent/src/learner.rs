//! One double-DQN update with PER importance weights and the SOS relabelling, and the
//! learner's checkpoints.
//!
//! Per update: ψ(s, ·, c) with gradients; ψ(s', ·, c) on a detached view of the same weights
//! (the double-DQN argmax); the target network ψ̄ on s' and on the rows that hand over to the
//! rest of their chain, in one forward. The Huber loss, its PER weights and its derivative are
//! host arithmetic; the graph backpropagates sum(ψ(s, ·, c) ⊙ G), G holding each row's
//! derivative at its action — identical gradients to the weighted Huber loss, two graph ops.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::adam::{clip_scale, Adam, AdamConfig};
use crate::net::{self, params_of, q_rows_with, Params, Rows, NAMES};
use crate::relabel::{base, double_dqn_target, handover_reward, huber, huber_grad, Base, RewardForm};
use crate::spec::{Chain, Spec, NUM_ACTIONS};
use crate::{AgentError, Result};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LearnerConfig {
    pub gamma: f64,
    pub rho: f64,
    pub grad_clip: f64,
    /// Copy the online network into the target every this many updates (0: never).
    pub target_update: u64,
    pub form: RewardForm,
    pub adam: AdamConfig,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        LearnerConfig { gamma: 0.9, rho: 0.0, grad_clip: 10.0, target_update: 1000, form: RewardForm::Paper, adam: AdamConfig::default() }
    }
}

/// One sampled transition as the learner reads it.
#[derive(Clone, Copy, Debug)]
pub struct Item<'a> {
    pub s: &'a [u8],
    pub s_next: &'a [u8],
    pub action: u8,
    pub skill_rewards: [f32; sim::MAX_SKILLS],
    /// The chain it was collected under.
    pub chain: Chain,
    /// PER importance weight.
    pub weight: f32,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct UpdateStats {
    /// Weighted Huber loss (mean over rows).
    pub loss: f64,
    /// Mean ψ(s, a, c) over rows.
    pub mean_q: f64,
    pub grad_norm: f64,
    pub rows: usize,
    /// Rows whose first skill succeeded and that took their reward from the rest of the chain.
    pub handovers: usize,
    /// Per item: the largest |TD error| over its rows (the new priority before ε and α).
    pub td_abs: Vec<f32>,
}

pub struct Learner {
    pub spec: Spec,
    pub config: LearnerConfig,
    vars: Vec<Var>,
    host: Vec<Vec<f32>>,
    shapes: Vec<Vec<usize>>,
    target: Params,
    /// The target network's first-layer projections: computed once per target sync.
    target_proj: Option<Tensor>,
    pub adam: Adam,
    pub updates: u64,
    rows_s: Rows,
    rows_n: Rows,
    rows_t: Rows,
}

struct Row {
    item: usize,
    base: Base,
}

impl Learner {
    pub fn new(spec: Spec, config: LearnerConfig, seed: u64) -> Result<Learner> {
        Learner::from_params(Params::init(&spec, seed)?, None, config, None, 0)
    }

    fn from_params(online: Params, target: Option<Params>, config: LearnerConfig, adam: Option<Adam>, updates: u64) -> Result<Learner> {
        let spec = online.spec;
        let shapes: Vec<Vec<usize>> = net::shapes(&spec).to_vec();
        let host: Vec<Vec<f32>> = online.tensors.iter().map(|t| t.flatten_all().and_then(|t| t.to_vec1::<f32>())).collect::<candle_core::Result<_>>()?;
        let sizes: Vec<usize> = host.iter().map(|h| h.len()).collect();
        let target = match target {
            Some(t) => t,
            None => deep_copy(&online)?,
        };
        Ok(Learner {
            spec,
            config,
            vars: net::vars(&online)?,
            host,
            shapes,
            target,
            target_proj: None,
            adam: adam.unwrap_or_else(|| Adam::new(config.adam, &sizes)),
            updates,
            rows_s: Rows::default(),
            rows_n: Rows::default(),
            rows_t: Rows::default(),
        })
    }

    /// The online network's current values.
    pub fn online(&self) -> Params {
        params_of(&self.spec, &self.vars)
    }

    /// The online weights as one flat vector (what the weights message carries).
    pub fn flat_weights(&self) -> Vec<f32> {
        self.host.concat()
    }

    /// One update on `items`. Each item trains on `chains` when given (relabelling every
    /// configured chain, like hindsight relabelling), else on the chain it was collected under.
    pub fn update(&mut self, items: &[Item], chains: &[Chain]) -> Result<UpdateStats> {
        let (stats, flat_grads) = self.gradients(items, chains)?;
        let scale = clip_scale(stats.grad_norm, self.config.grad_clip);
        self.adam.step(&mut self.host, &flat_grads, scale);
        for ((v, h), shape) in self.vars.iter().zip(&self.host).zip(&self.shapes) {
            v.set(&Tensor::from_slice(h, shape.as_slice(), &Device::Cpu)?)?;
        }
        self.updates += 1;
        if self.config.target_update > 0 && self.updates % self.config.target_update == 0 {
            self.sync_target()?;
        }
        Ok(stats)
    }

    /// The loss statistics and the gradient of every parameter (NAMES order, flat) for one
    /// batch, without changing anything.
    pub fn gradients(&mut self, items: &[Item], chains: &[Chain]) -> Result<(UpdateStats, Vec<Vec<f32>>)> {
        let spec = self.spec;
        let (form, rho, gamma) = (self.config.form, self.config.rho, self.config.gamma);
        self.rows_s.clear();
        self.rows_n.clear();
        self.rows_t.clear();
        let mut rows = Vec::new();
        let mut handover_obs = Vec::new();
        for (i, it) in items.iter().enumerate() {
            let own = [it.chain];
            for chain in if chains.is_empty() { &own[..] } else { chains } {
                let b = base(chain, &it.skill_rewards, rho);
                self.rows_s.push(&spec, it.s, chain);
                self.rows_n.push(&spec, it.s_next, chain);
                if let Base::Handover { rest } = b {
                    handover_obs.push((if form == RewardForm::Paper { it.s } else { it.s_next }, rest));
                }
                rows.push(Row { item: i, base: b });
            }
        }
        if rows.is_empty() {
            return Err(AgentError::Invalid("an update needs at least one item".into()));
        }
        // ψ̄ on s' for every row, then on the hand-over rows.
        self.rows_t.cells.extend_from_slice(&self.rows_n.cells);
        self.rows_t.extra.extend_from_slice(&self.rows_n.extra);
        self.rows_t.n = self.rows_n.n;
        for (obs, rest) in &handover_obs {
            self.rows_t.push(&spec, obs, rest);
        }
        let online = self.online();
        let detached = online.detach();
        // One set of online projections serves s and s'. The first layer's cell part stays out
        // of autograd: backpropagation stops at the gathered sums, and the gradients of
        // `l1.cells` and `embed` are formed from theirs by hand (`first_layer_grads`).
        let proj = detached.projections()?;
        let (cells, extra) = self.rows_s.tensors(&spec)?;
        let gathered = Var::from_tensor(&detached.gather(&proj, &cells, self.rows_s.n)?)?;
        let q_s = online.forward_gathered(gathered.as_tensor(), &extra)?;
        let q_s_host: Vec<f32> = q_s.flatten_all()?.to_vec1()?;
        let q_n = q_rows_with(&detached, &proj, &self.rows_n)?;
        if self.target_proj.is_none() {
            self.target_proj = Some(self.target.projections()?);
        }
        let q_t = q_rows_with(&self.target, self.target_proj.as_ref().expect("just computed"), &self.rows_t)?;

        let n_rows = rows.len();
        let mut g = vec![0f32; n_rows * NUM_ACTIONS];
        let mut stats = UpdateStats { rows: n_rows, td_abs: vec![0.0; items.len()], ..Default::default() };
        let mut next_handover = n_rows;
        for (j, row) in rows.iter().enumerate() {
            let it = &items[row.item];
            let a = (it.action as usize).min(NUM_ACTIONS - 1);
            let (reward, terminal) = match row.base {
                Base::Plain { reward, terminal } => (reward, terminal),
                Base::Pending => (0.0, false),
                Base::Handover { .. } => {
                    let r = handover_reward(form, &q_t[next_handover], a, gamma);
                    next_handover += 1;
                    stats.handovers += 1;
                    (r, true)
                }
            };
            let y = double_dqn_target(reward, terminal, gamma, &q_n[j], &q_t[j]);
            let q = q_s_host[j * NUM_ACTIONS + a];
            let delta = q - y;
            let w = it.weight / n_rows as f32;
            stats.loss += (w * huber(delta)) as f64;
            stats.mean_q += q as f64 / n_rows as f64;
            g[j * NUM_ACTIONS + a] = w * huber_grad(delta);
            stats.td_abs[row.item] = stats.td_abs[row.item].max(delta.abs());
        }
        let g = Tensor::from_slice(&g, (n_rows, NUM_ACTIONS), &Device::Cpu)?;
        let grads = (q_s * g)?.sum_all()?.backward()?;
        let (i_embed, i_cells) = (name_index("embed"), name_index("l1.cells"));
        let (mut d_embed, mut d_cells) = (vec![0f32; self.host[i_embed].len()], vec![0f32; self.host[i_cells].len()]);
        if let Some(d_gathered) = grads.get(gathered.as_tensor()) {
            let d_gathered = d_gathered.flatten_all()?.to_vec1::<f32>()?;
            let rows_p = spec.cells * crate::spec::NUM_OBJECTS;
            let mut d_proj = vec![0f32; rows_p * spec.hidden];
            net::scatter_sum(&d_gathered, &self.rows_s.cells, rows_p, spec.hidden, spec.cells, &mut d_proj);
            net::first_layer_grads(&d_proj, &self.host[i_embed], &self.host[i_cells], spec.cells, spec.embed, spec.hidden, &mut d_cells, &mut d_embed);
        }
        let mut flat_grads = Vec::with_capacity(self.vars.len());
        let mut sq = 0f64;
        for (i, (v, h)) in self.vars.iter().zip(&self.host).enumerate() {
            let gv = if i == i_embed {
                std::mem::take(&mut d_embed)
            } else if i == i_cells {
                std::mem::take(&mut d_cells)
            } else {
                match grads.get(v.as_tensor()) {
                    Some(t) => t.flatten_all()?.to_vec1::<f32>()?,
                    None => vec![0.0; h.len()],
                }
            };
            sq += crate::adam::sum_squares(&gv);
            flat_grads.push(gv);
        }
        stats.grad_norm = sq.sqrt();
        Ok((stats, flat_grads))
    }

    /// A learner with given online and target weights (tests, golden values).
    pub fn with_weights(online: Params, target: Params, config: LearnerConfig) -> Result<Learner> {
        Learner::from_params(online, Some(target), config, None, 0)
    }

    pub fn sync_target(&mut self) -> Result<()> {
        self.target = deep_copy(&self.online())?;
        self.target_proj = None;
        Ok(())
    }

    /// Writes a complete checkpoint (online and target weights, Adam's moments and step, the
    /// update count and `extra` metadata) atomically: the tensors to a temp file renamed into
    /// place, then the metadata the same way — a checkpoint without its metadata is incomplete
    /// and never resumed. Keeps the `keep` newest.
    pub fn save_checkpoint(&self, dir: &Path, extra: serde_json::Value, keep: usize) -> Result<PathBuf> {
        let file_err = |p: &Path, e: &dyn std::fmt::Display| AgentError::File { path: p.display().to_string(), message: e.to_string() };
        std::fs::create_dir_all(dir).map_err(|e| file_err(dir, &e))?;
        let stem = format!("ckpt-{:010}", self.updates);
        let tensors_path = dir.join(format!("{stem}.safetensors"));
        let mut map: HashMap<String, Tensor> = HashMap::new();
        let online = self.online();
        for (i, name) in NAMES.iter().enumerate() {
            let shape = self.shapes[i].as_slice();
            map.insert(format!("online.{name}"), online.tensors[i].clone());
            map.insert(format!("target.{name}"), self.target.tensors[i].clone());
            map.insert(format!("adam_m.{name}"), Tensor::from_slice(&self.adam.m[i], shape, &Device::Cpu)?);
            map.insert(format!("adam_v.{name}"), Tensor::from_slice(&self.adam.v[i], shape, &Device::Cpu)?);
        }
        let tmp = dir.join(format!("{stem}.safetensors.tmp"));
        candle_core::safetensors::save(&map, &tmp)?;
        std::fs::rename(&tmp, &tensors_path).map_err(|e| file_err(&tensors_path, &e))?;
        let meta = CheckpointMeta { format: CHECKPOINT_FORMAT, updates: self.updates, adam_t: self.adam.t, spec: self.spec, config: self.config, tensors: format!("{stem}.safetensors"), extra };
        let meta_path = dir.join(format!("{stem}.json"));
        let tmp = dir.join(format!("{stem}.json.tmp"));
        std::fs::write(&tmp, serde_json::to_vec_pretty(&meta).expect("metadata serialises")).map_err(|e| file_err(&tmp, &e))?;
        std::fs::rename(&tmp, &meta_path).map_err(|e| file_err(&meta_path, &e))?;
        for old in list_checkpoints(dir).into_iter().skip(keep.max(1)) {
            let _ = std::fs::remove_file(old.with_extension("safetensors"));
            let _ = std::fs::remove_file(old);
        }
        Ok(meta_path)
    }

    /// Resumes from the newest complete checkpoint in `dir` that fits `spec`; None when there is
    /// none. Incomplete or unreadable ones are skipped (and reported in the error list).
    pub fn resume(dir: &Path, spec: &Spec, config: LearnerConfig) -> Result<Option<(Learner, CheckpointMeta)>> {
        for meta_path in list_checkpoints(dir) {
            match load_checkpoint(&meta_path, spec) {
                Ok((online, target, m, v, meta)) => {
                    let mut adam = Adam::new(config.adam, &[]);
                    adam.m = m;
                    adam.v = v;
                    adam.t = meta.adam_t;
                    let learner = Learner::from_params(online, Some(target), config, Some(adam), meta.updates)?;
                    return Ok(Some((learner, meta)));
                }
                Err(e) => eprintln!("skipping checkpoint {}: {e}", meta_path.display()),
            }
        }
        Ok(None)
    }
}

fn name_index(name: &str) -> usize {
    NAMES.iter().position(|n| *n == name).expect("parameter name")
}

pub const CHECKPOINT_FORMAT: u32 = 1;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CheckpointMeta {
    pub format: u32,
    pub updates: u64,
    pub adam_t: u64,
    pub spec: Spec,
    pub config: LearnerConfig,
    pub tensors: String,
    pub extra: serde_json::Value,
}

/// Checkpoint metadata files of `dir`, newest first.
pub fn list_checkpoints(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "json") && p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("ckpt-")))
        .collect();
    v.sort();
    v.reverse();
    v
}

type Loaded = (Params, Params, Vec<Vec<f32>>, Vec<Vec<f32>>, CheckpointMeta);

fn load_checkpoint(meta_path: &Path, spec: &Spec) -> Result<Loaded> {
    let err = |m: String| AgentError::File { path: meta_path.display().to_string(), message: m };
    let text = std::fs::read(meta_path).map_err(|e| err(e.to_string()))?;
    let meta: CheckpointMeta = serde_json::from_slice(&text).map_err(|e| err(format!("bad metadata: {e}")))?;
    if meta.format != CHECKPOINT_FORMAT {
        return Err(err(format!("checkpoint format {} (this build reads {CHECKPOINT_FORMAT})", meta.format)));
    }
    if meta.spec != *spec {
        return Err(err(format!("network {:?} does not fit this config's {:?}", meta.spec, spec)));
    }
    let map = candle_core::safetensors::load(meta_path.with_file_name(&meta.tensors), &Device::Cpu)?;
    let shapes = net::shapes(spec);
    let take = |prefix: &str| -> Result<Vec<Tensor>> {
        NAMES
            .iter()
            .zip(&shapes)
            .map(|(n, shape)| {
                let t = map.get(&format!("{prefix}.{n}")).ok_or_else(|| err(format!("missing tensor {prefix}.{n}")))?;
                if t.dims() != shape.as_slice() {
                    return Err(err(format!("tensor {prefix}.{n} has shape {:?}, expected {shape:?}", t.dims())));
                }
                Ok(t.clone())
            })
            .collect()
    };
    let host = |ts: Vec<Tensor>| -> Result<Vec<Vec<f32>>> { ts.iter().map(|t| Ok(t.flatten_all()?.to_vec1::<f32>()?)).collect() };
    let online = Params { spec: *spec, tensors: take("online")? };
    let target = Params { spec: *spec, tensors: take("target")? };
    let m = host(take("adam_m")?)?;
    let v = host(take("adam_v")?)?;
    Ok((online, target, m, v, meta))
}

/// Loads just the online weights of a checkpoint (the executor's `checkpoint` option, `sos eval`).
pub fn load_policy(path: &Path, spec: &Spec) -> Result<Params> {
    Ok(load_policy_with_meta(path, spec)?.0)
}

/// The online weights of a checkpoint (a metadata file, or a folder: its newest complete one)
/// and its metadata.
pub fn load_policy_with_meta(path: &Path, spec: &Spec) -> Result<(Params, CheckpointMeta)> {
    let meta_path = if path.is_dir() {
        list_checkpoints(path).into_iter().next().ok_or_else(|| AgentError::File { path: path.display().to_string(), message: "no complete checkpoint here".into() })?
    } else {
        path.to_path_buf()
    };
    let (online, _, _, _, meta) = load_checkpoint(&meta_path, spec)?;
    Ok((online, meta))
}

fn deep_copy(p: &Params) -> Result<Params> {
    Ok(Params { spec: p.spec, tensors: p.tensors.iter().map(|t| t.copy()).collect::<candle_core::Result<_>>()? })
}
