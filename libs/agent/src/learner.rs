//! One double-DQN update with PER importance weights and the SOS relabelling (its checkpoints:
//! `checkpoint.rs`).
//!
//! Per update: ψ(s, ·, c), keeping its activations; ψ(s', ·, c) with the same weights (the
//! double-DQN argmax); the target network ψ̄ on s' and on the rows that hand over to the rest
//! of their chain, in one forward. The Huber loss, its PER weights and its derivative G are host
//! arithmetic, and the backward pass of sum(ψ(s, ·, c) ⊙ G) is written out by hand
//! ([`Params::backward_host`], `net::first_layer_grads`): the matrix products are candle's,
//! the rest is a few host loops where candle's autograd ran ~40 small tensor ops. The golden
//! test checks every gradient against PyTorch's autograd, and a unit test against candle's.
//! Adam then steps each parameter inside its tensor's storage.

use std::cell::RefCell;

use candle_core::{CpuStorage, InplaceOp1, Layout, Var};
use serde::{Deserialize, Serialize};

use crate::adam::{clip_scale, Adam, AdamConfig, StepConstants};
use crate::net::{self, params_of, Params, Rows, EMBED, L1_CELLS, L1_EXTRA};
use crate::relabel::{
    base, double_dqn_target, handover_reward, huber, huber_grad, Base, RewardForm,
};
use crate::spec::{Chain, Spec};
use crate::{AgentError, Result};

pub use crate::checkpoint::{
    list_checkpoints, load_policy, load_policy_with_meta, CheckpointMeta, CHECKPOINT_FORMAT,
};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LearnerConfig {
    pub gamma: f64,
    pub rho: f64,
    pub grad_clip: f64,
    /// Copy the online network into the target every this many updates (0: never).
    pub target_update: u64,
    pub form: RewardForm,
    pub adam: AdamConfig,
    /// The high level (paper §3, "nth-Order HRL"): items are SMDP transitions of a chain that
    /// ran `steps` = k env steps for the task return `reward` = R = Σ γ^t r_t; the target is
    /// R + γ^k(1 − terminated)·Q̄(s', argmax Q(s', ·)), with no relabelling.
    #[serde(default)]
    pub smdp: bool,
    /// With chains to relabel for: each item trains on its own chain and this many − 1 others
    /// drawn without replacement from them, afresh every update (0, or at least as many as
    /// there are chains: all of them). A cheaper hindsight relabelling when chains are many.
    #[serde(default)]
    pub relabel_sample: usize,
    /// With `relabel_sample`: every single-skill chain of the set is always among an item's
    /// rows, beside its own chain and the others drawn. The singles are what every chain's
    /// hand-over values come from; drawn among many pairs they would get a fraction of the rows.
    #[serde(default)]
    pub relabel_singles: bool,
    /// With `relabel_sample`: an item whose transition finished a skill (its reward above ρ)
    /// takes every chain that starts with that skill, its hand-over rows, before the others are
    /// drawn; they count among the `relabel_sample` − 1. Drawn uniformly, a pair's hand-over
    /// meets the few transitions that finish its first skill only by chance.
    #[serde(default)]
    pub relabel_handovers: bool,
    /// A higher-order row whose first skill has not succeeded keeps that skill's reward below ρ
    /// (Crafting's distance bonus) instead of 0: the pairs' first skills get the shaping the
    /// single skills learn from. The paper's eq. 1 gives 0 (false).
    #[serde(default)]
    pub pending_bonus: bool,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        LearnerConfig {
            gamma: 0.9,
            rho: 0.0,
            grad_clip: 10.0,
            target_update: 1000,
            form: RewardForm::Paper,
            adam: AdamConfig::default(),
            smdp: false,
            relabel_sample: 0,
            relabel_singles: false,
            relabel_handovers: false,
            pending_bonus: false,
        }
    }
}

/// One sampled transition as the learner reads it.
#[derive(Clone, Copy, Debug)]
pub struct Item<'a> {
    pub s: &'a [u8],
    pub s_next: &'a [u8],
    /// The action: a low-level action, or the high level's chain index.
    pub action: u8,
    pub skill_rewards: [f32; sim::MAX_SKILLS],
    /// The task's reward (the high level's R over the chain's steps; skills do not read it).
    pub reward: f32,
    /// The task's goal held at s' (the high level's termination; skills terminate on their
    /// own success instead).
    pub terminated: bool,
    /// The chain it was collected under.
    pub chain: Chain,
    /// PER importance weight.
    pub weight: f32,
    /// The env steps it spans: 1 for a skill's transition; for the high level, the chain's k
    /// (0 reads as 1).
    pub steps: u8,
}

#[cfg(test)]
impl<'a> Item<'a> {
    /// A skill transition for the unit tests: s' = s, no task reward, not terminal, weight 1,
    /// one step.
    pub(crate) fn skill_step(
        obs: &'a [u8],
        action: u8,
        skill_rewards: [f32; sim::MAX_SKILLS],
        chain: Chain,
    ) -> Item<'a> {
        Item {
            s: obs,
            s_next: obs,
            action,
            skill_rewards,
            reward: 0.0,
            terminated: false,
            chain,
            weight: 1.0,
            steps: 1,
        }
    }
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
    /// Per row: its target y (relabelled, double DQN, discounted for n-step rows).
    pub targets: Vec<f32>,
}

pub struct Learner {
    pub spec: Spec,
    pub config: LearnerConfig,
    /// The online network. Adam updates these in place, in their tensors' storage.
    vars: Vec<Var>,
    pub(crate) target: Params,
    /// The target network's first-layer projections: computed once per target sync.
    target_proj: Option<Vec<f32>>,
    /// The online network's, for the pairs (`want`) a batch holds.
    proj: Vec<f32>,
    want: Vec<bool>,
    pub adam: Adam,
    pub updates: u64,
    /// The workspaces of a batch's shards ([`SHARDS`]).
    work: Vec<Work>,
    /// Threads the shards run on (1: one after another on the caller's).
    threads: usize,
    /// The gradients of the last backward pass (NAMES order), and Σ d(l1.cells)², formed with it.
    grads: Vec<Vec<f32>>,
    cells_sq: f64,
}

/// An update's items are cut in this many shards (contiguous, the first the larger): each
/// shard's forward and backward run on their own, and their gradients are summed in shard
/// order. The cut depends on the batch alone, so an update's numbers are the same whether the
/// shards run on one thread or on several ([`Learner::set_threads`]).
pub const SHARDS: usize = 2;

struct Row {
    item: usize,
    base: Base,
}

/// One shard's workspace: its items' rows, gathers and groups, what its forward kept for the
/// backward, and its gradients (all but `l1.cells` and `embed`, which are formed once from
/// every shard's per-item sums).
#[derive(Default)]
struct Work {
    /// The shard's first item in the batch.
    lo: usize,
    rows_s: Rows,
    rows_n: Rows,
    rows_t: Rows,
    rows: Vec<Row>,
    /// (item, the rest of its chain, its row in `rows_s`, in `rows_n`) of each hand-over row.
    handovers: Vec<(usize, Chain, usize, usize)>,
    idx_s: Vec<u32>,
    idx_n: Vec<u32>,
    idx_t: Vec<u32>,
    group: Vec<usize>,
    group_t: Vec<usize>,
    objects_out: Option<net::ObjectsKept>,
    grads: Vec<Vec<f32>>,
    /// [items, hidden]: dL/d(first layer) summed over each item's rows.
    d_item: Vec<f32>,
}

/// A shard's share of an update's statistics.
#[derive(Default)]
struct Partial {
    rows: usize,
    loss: f64,
    mean_q: f64,
    handovers: usize,
    td_abs: Vec<f32>,
    targets: Vec<f32>,
}

/// What every shard's forward and backward read.
struct Shared<'a> {
    spec: Spec,
    config: LearnerConfig,
    online: &'a Params,
    target: &'a Params,
    proj: &'a [f32],
    target_proj: &'a [f32],
    /// Rows of the whole batch (each row's loss weighs 1/rows of it).
    rows: usize,
}

impl Work {
    fn new(sizes: &[usize]) -> Work {
        Work {
            grads: sizes
                .iter()
                .enumerate()
                .map(|(k, &n)| {
                    if k == L1_CELLS || k == EMBED {
                        Vec::new()
                    } else {
                        vec![0.0; n]
                    }
                })
                .collect(),
            ..Default::default()
        }
    }

    /// Encodes the items `lo..lo + items.len()` of a batch into the shard's rows: each item's
    /// own chain or its relabelled ones (drawn by (update, item in the batch)), the rows on s
    /// and s', and the target rows (s' for every row, then each hand-over row's rest of its
    /// chain, on s' or in the paper's form on s).
    fn prepare(
        &mut self,
        spec: &Spec,
        config: &LearnerConfig,
        items: &[Item],
        lo: usize,
        chains: &[Chain],
        update: u64,
    ) {
        let c = spec.cells;
        self.lo = lo;
        for r in [&mut self.rows_s, &mut self.rows_n, &mut self.rows_t] {
            r.clear();
        }
        for v in [&mut self.idx_s, &mut self.idx_n, &mut self.idx_t] {
            v.clear();
        }
        self.rows.clear();
        self.handovers.clear();
        let bonus = if config.pending_bonus { 1.0 } else { 0.0 };
        for (i, it) in items.iter().enumerate() {
            let row_chains = row_chains(config, it, lo + i, chains, update);
            // Each observation is encoded once: its cells into the item's gather indices, its
            // dense inputs into the first row; the item's other rows copy them under their chain.
            let (first_s, first_n) = (self.rows_s.n, self.rows_n.n);
            spec.encode(
                it.s,
                &row_chains[0],
                &mut self.idx_s,
                &mut self.rows_s.extra,
            );
            spec.encode(
                it.s_next,
                &row_chains[0],
                &mut self.idx_n,
                &mut self.rows_n.extra,
            );
            self.rows_s.n += 1;
            self.rows_n.n += 1;
            for (r, chain) in row_chains.iter().enumerate() {
                if r > 0 {
                    self.rows_s.push_like(spec, first_s, chain);
                    self.rows_n.push_like(spec, first_n, chain);
                }
                let b = if config.smdp {
                    Base::Plain {
                        reward: it.reward,
                        terminal: it.terminated,
                    }
                } else {
                    base(chain, &it.skill_rewards, config.rho, bonus)
                };
                if let Base::Handover { rest } = b {
                    self.handovers.push((i, rest, first_s, first_n));
                }
                self.rows.push(Row { item: i, base: b });
            }
        }
        self.group.clear();
        self.group.extend(self.rows.iter().map(|r| r.item));
        // ψ̄ on s' for every row, then on the hand-over rows (s' or, in the paper's form, s).
        self.rows_t.extra.extend_from_slice(&self.rows_n.extra);
        self.rows_t.n = self.rows_n.n;
        self.idx_t.extend_from_slice(&self.idx_n);
        self.group_t.clear();
        self.group_t.extend_from_slice(&self.group);
        let mut s_group: Vec<Option<usize>> = vec![None; items.len()];
        for &(i, rest, row_s, row_n) in &self.handovers {
            if config.form == RewardForm::Paper {
                self.rows_t.push_from(spec, &self.rows_s, row_s, &rest);
                let g = *s_group[i].get_or_insert_with(|| {
                    self.idx_t
                        .extend_from_slice(&self.idx_s[i * c..(i + 1) * c]);
                    self.idx_t.len() / c - 1
                });
                self.group_t.push(g);
            } else {
                self.rows_t.push_from(spec, &self.rows_n, row_n, &rest);
                self.group_t.push(i);
            }
        }
    }

    /// The shard's forward passes, its rows' losses and targets (its statistics), and its
    /// backward pass into `grads` and `d_item`.
    fn compute(&mut self, items: &[Item], sh: &Shared) -> Result<Partial> {
        let (spec, online) = (&sh.spec, sh.online);
        let (form, gamma) = (sh.config.form, sh.config.gamma);
        let n_rows = self.rows.len();
        let (pre, kept) =
            online.first_layer_kept(sh.proj, &self.idx_s, Some(&self.group), &self.rows_s.extra)?;
        self.objects_out = kept;
        let g_n =
            online.first_layer_host(sh.proj, &self.idx_n, Some(&self.group), &self.rows_n.extra)?;
        let g_t = sh.target.first_layer_host(
            sh.target_proj,
            &self.idx_t,
            Some(&self.group_t),
            &self.rows_t.extra,
        )?;
        let act = online.forward_host(pre, n_rows)?;
        let q_n = online.q_from_first_layer(g_n, n_rows)?;
        let q_t = sh.target.q_from_first_layer(g_t, self.rows_t.n)?;

        let n_actions = spec.actions;
        let mut g = vec![0f32; n_rows * n_actions];
        let mut part = Partial {
            rows: n_rows,
            td_abs: vec![0.0; items.len()],
            targets: Vec::with_capacity(n_rows),
            ..Default::default()
        };
        let mut next_handover = n_rows;
        for (j, row) in self.rows.iter().enumerate() {
            let it = &items[row.item];
            let a = (it.action as usize).min(n_actions - 1);
            let (reward, terminal) = match row.base {
                Base::Plain { reward, terminal } => (reward, terminal),
                Base::Pending { reward } => (reward, false),
                Base::Handover { .. } => {
                    let r = handover_reward(form, q_t.row(next_handover), a, gamma);
                    next_handover += 1;
                    part.handovers += 1;
                    (r, true)
                }
            };
            let y = if sh.config.smdp {
                // The SMDP target: the chain's return, then γ^k past its k steps.
                double_dqn_target(
                    reward,
                    terminal,
                    gamma.powi(it.steps.max(1) as i32),
                    q_n.row(j),
                    q_t.row(j),
                )
            } else {
                double_dqn_target(reward, terminal, gamma, q_n.row(j), q_t.row(j))
            };
            let q = act.q.row(j)[a];
            part.targets.push(y);
            let delta = q - y;
            let w = it.weight / sh.rows as f32;
            part.loss += (w * huber(delta)) as f64;
            part.mean_q += q as f64 / sh.rows as f64;
            g[j * n_actions + a] = w * huber_grad(delta);
            part.td_abs[row.item] = part.td_abs[row.item].max(delta.abs());
        }
        self.backprop(spec, online, &act, &g, items.len())?;
        Ok(part)
    }

    /// The gradients of every parameter but `l1.cells` and `embed` into `grads` from dL/dψ `g`
    /// of the shard's rows on s: the layers above the first by hand, then the first layer's
    /// dense part and the object set encoder's per row; and dL/d(first layer) summed over each
    /// of the `items` items' rows into `d_item` (what reaches `l1.cells` and `embed`).
    fn backprop(
        &mut self,
        spec: &Spec,
        online: &Params,
        act: &net::Activations,
        g: &[f32],
        items: usize,
    ) -> Result<()> {
        let h = spec.hidden;
        let d_pre = online.backward_host(act, g, &mut self.grads)?;
        self.grads[L1_EXTRA].fill(0.0);
        net::sparse_product_grad(
            &self.rows_s.extra,
            spec.extra(),
            &d_pre,
            h,
            &mut self.grads[L1_EXTRA],
        );
        // The object set encoder reads each row's dense inputs (its chain) with its objects: its
        // gradients come through what the forward kept of these rows.
        if let Some(kept) = self.objects_out.take() {
            online.object_grads_of(&kept, &d_pre, &mut self.grads)?;
        }
        self.d_item.clear();
        if spec.positions {
            self.d_item.resize(items * h, 0.0);
            for (j, &i) in self.group.iter().enumerate() {
                for (a, &b) in self.d_item[i * h..(i + 1) * h]
                    .iter_mut()
                    .zip(&d_pre[j * h..(j + 1) * h])
                {
                    *a += b;
                }
            }
        }
        Ok(())
    }
}

impl Learner {
    pub fn new(spec: Spec, config: LearnerConfig, seed: u64) -> Result<Learner> {
        Learner::from_params(Params::init(&spec, seed)?, None, config, None, 0)
    }

    pub(crate) fn from_params(
        online: Params,
        target: Option<Params>,
        config: LearnerConfig,
        adam: Option<Adam>,
        updates: u64,
    ) -> Result<Learner> {
        let spec = online.spec;
        let sizes: Vec<usize> = net::shapes(&spec)
            .iter()
            .map(|s| s.iter().product())
            .collect();
        let target = match target {
            Some(t) => t,
            None => deep_copy(&online)?,
        };
        Ok(Learner {
            spec,
            config,
            vars: net::vars(&online)?,
            target,
            target_proj: None,
            adam: adam.unwrap_or_else(|| Adam::new(config.adam, &sizes)),
            updates,
            work: (0..SHARDS).map(|_| Work::new(&sizes)).collect(),
            threads: 1,
            grads: sizes.iter().map(|&n| vec![0.0; n]).collect(),
            cells_sq: 0.0,
            proj: vec![0.0; spec.projection_rows() * spec.hidden],
            want: vec![false; spec.projection_rows()],
        })
    }

    /// Runs an update's shards on up to `threads` threads (at least 1; more than [`SHARDS`]
    /// use no more). The numbers are the same on any count: only the wall time changes.
    pub fn set_threads(&mut self, threads: usize) {
        self.threads = threads.clamp(1, SHARDS);
    }

    /// The rows each of `items` would train on at the next update (its chains, as
    /// [`Learner::update`] relabels them).
    pub fn rows_per_item(&self, items: &[Item], chains: &[Chain]) -> Vec<usize> {
        items
            .iter()
            .enumerate()
            .map(|(i, it)| row_chains(&self.config, it, i, chains, self.updates).len())
            .collect()
    }

    /// The online network's current values. The tensors are shared with the learner, whose
    /// updates change them in place: an actor that must hold one version takes
    /// [`Learner::online_copy`].
    pub fn online(&self) -> Params {
        params_of(&self.spec, &self.vars)
    }

    /// A copy of the online network that later updates leave alone.
    pub fn online_copy(&self) -> Result<Params> {
        deep_copy(&self.online())
    }

    /// The online weights as one flat vector (what the weights message carries).
    pub fn flat_weights(&self) -> Vec<f32> {
        let mut flat = Vec::with_capacity(net::param_count(&self.spec));
        for v in &self.vars {
            net::with_values(v, |x| flat.extend_from_slice(x))
                .expect("the online weights are f32 CPU tensors");
        }
        flat
    }

    /// One update on `items`. Each item trains on `chains` when given (relabelling every
    /// configured chain, like hindsight relabelling), else on the chain it was collected under.
    /// Adam steps each parameter in place, in its tensor's storage.
    ///
    /// A non-finite loss or gradient is an error, and nothing is changed: NaN weights must never
    /// be trained on, published or checkpointed.
    pub fn update(&mut self, items: &[Item], chains: &[Chain]) -> Result<UpdateStats> {
        let mut stats = self.backward(items, chains)?;
        stats.grad_norm = self.grad_norm();
        if !stats.loss.is_finite() || !stats.grad_norm.is_finite() {
            return Err(AgentError::Invalid(format!(
                "non-finite loss {} or gradient norm {} at update {}: the weights or the batch are damaged",
                stats.loss,
                stats.grad_norm,
                self.updates + 1
            )));
        }
        self.apply(stats.grad_norm)?;
        Ok(stats)
    }

    /// Adam's step on the last backward pass's gradients (clipped to `grad_clip` by their
    /// norm), then the target sync when one is due. Without the per-position encodings,
    /// `l1.cells` and `embed` are read by nothing and their gradients are always zero: Adam
    /// would leave them as they are (zero moments, zero steps), so it skips them.
    fn apply(&mut self, grad_norm: f64) -> Result<()> {
        let k = self
            .adam
            .begin_step(clip_scale(grad_norm, self.config.grad_clip));
        let positions = self.spec.positions;
        for (i, (var, g)) in self.vars.iter().zip(&self.grads).enumerate() {
            if !positions && (i == L1_CELLS || i == EMBED) {
                continue;
            }
            var.inplace_op1(&AdamInPlace {
                adam: RefCell::new(&mut self.adam),
                i,
                g,
                k,
            })?;
        }
        self.updates += 1;
        if self.config.target_update > 0 && self.updates % self.config.target_update == 0 {
            self.sync_target()?;
        }
        Ok(())
    }

    /// Regression instead of TD, for probes of what the network can hold (not the learning
    /// loop): one step of the same Adam, forward and backward on the mean squared error of ψ
    /// against `targets`, every action of every row. Each observation is encoded once and
    /// takes a row for each of its chains; `targets` holds the rows' ψ in that order, row-major.
    /// Returns the loss before the step.
    pub fn regress(&mut self, items: &[(&[u8], &[Chain])], targets: &[f32]) -> Result<f64> {
        let spec = self.spec;
        let mut work = std::mem::take(&mut self.work[0]);
        work.rows_s.clear();
        work.idx_s.clear();
        work.group.clear();
        for (i, (obs, chains)) in items.iter().enumerate() {
            let Some((head, rest)) = chains.split_first() else {
                self.work[0] = work;
                return Err(AgentError::Invalid(format!(
                    "item {i} has no chain to regress"
                )));
            };
            let first = work.rows_s.n;
            spec.encode(obs, head, &mut work.idx_s, &mut work.rows_s.extra);
            work.rows_s.n += 1;
            work.group.push(i);
            for chain in rest {
                work.rows_s.push_like(&spec, first, chain);
                work.group.push(i);
            }
        }
        let (n_rows, n_actions) = (work.rows_s.n, spec.actions);
        if n_rows == 0 || targets.len() != n_rows * n_actions {
            self.work[0] = work;
            return Err(AgentError::Invalid(format!(
                "{} targets for {n_rows} rows of {n_actions} actions",
                targets.len()
            )));
        }
        let online = self.online();
        let result = (|| {
            self.want_projections(&online, &[&work.idx_s])?;
            let (pre, kept) = online.first_layer_kept(
                &self.proj,
                &work.idx_s,
                Some(&work.group),
                &work.rows_s.extra,
            )?;
            work.objects_out = kept;
            let act = online.forward_host(pre, n_rows)?;
            let n = targets.len() as f32;
            let mut g = vec![0f32; targets.len()];
            let mut loss = 0.0;
            for ((g, &q), &y) in g.iter_mut().zip(&act.q.values).zip(targets) {
                loss += ((q - y) * (q - y) / n) as f64;
                *g = 2.0 * (q - y) / n;
            }
            work.backprop(&spec, &online, &act, &g, items.len())?;
            Ok::<_, AgentError>(loss)
        })();
        self.work[0] = work;
        let loss = result?;
        self.merge(1)?;
        self.apply(self.grad_norm())?;
        Ok(loss)
    }

    /// The online network's projections of the (position, object) pairs the gathers in `idx`
    /// hold, into `proj` (nothing without the per-position encodings).
    fn want_projections(&mut self, online: &Params, idx: &[&[u32]]) -> Result<()> {
        if !self.spec.positions {
            return Ok(());
        }
        let rows_p = self.want.len();
        let clamp = |r: &u32| (*r as usize).min(rows_p - 1);
        for r in idx.iter().flat_map(|v| v.iter()) {
            self.want[clamp(r)] = true;
        }
        online.host_projections_into(Some(&self.want), &mut self.proj)?;
        for r in idx.iter().flat_map(|v| v.iter()) {
            self.want[clamp(r)] = false;
        }
        Ok(())
    }

    /// The gradients of the first `shards` workspaces summed in shard order into `grads`, then
    /// `l1.cells` and `embed` from every item's dL/d(first layer) (zero without the
    /// per-position encodings).
    fn merge(&mut self, shards: usize) -> Result<()> {
        let spec = self.spec;
        let (c, h) = (spec.cells, spec.hidden);
        let work = &self.work[..shards];
        for (k, g) in self.grads.iter_mut().enumerate() {
            if k == L1_CELLS || k == EMBED {
                continue;
            }
            g.copy_from_slice(&work[0].grads[k]);
            for w in &work[1..] {
                for (a, &b) in g.iter_mut().zip(&w.grads[k]) {
                    *a += b;
                }
            }
        }
        let (low, high) = self.grads.split_at_mut(L1_CELLS);
        let (d_embed, d_cells) = (&mut low[EMBED], &mut high[0]);
        d_embed.fill(0.0);
        if !spec.positions {
            d_cells.fill(0.0);
            self.cells_sq = 0.0;
            return Ok(());
        }
        // Every item's sums and gathers, in batch order: one shard's as they are.
        let joined: (Vec<f32>, Vec<u32>);
        let (d_item, idx): (&[f32], &[u32]) = match work {
            [w] => (&w.d_item, &w.idx_s),
            _ => {
                joined = (
                    work.iter().flat_map(|w| w.d_item.iter().copied()).collect(),
                    work.iter().flat_map(|w| w.idx_s.iter().copied()).collect(),
                );
                (&joined.0, &joined.1)
            }
        };
        self.cells_sq = net::with_values(&self.vars[EMBED], |e| {
            net::with_values(&self.vars[L1_CELLS], |w1| {
                net::first_layer_grads(d_item, idx, e, w1, c, spec.embed, h, d_cells, d_embed)
            })
        })??;
        Ok(())
    }

    /// The loss statistics and the gradient of every parameter (NAMES order, flat) for one
    /// batch, without changing anything.
    pub fn gradients(
        &mut self,
        items: &[Item],
        chains: &[Chain],
    ) -> Result<(UpdateStats, Vec<Vec<f32>>)> {
        let mut stats = self.backward(items, chains)?;
        stats.grad_norm = self.grad_norm();
        Ok((stats, self.grads.clone()))
    }

    /// The L2 norm of the last backward pass's gradients (that of `l1.cells` was summed as it
    /// was formed).
    fn grad_norm(&self) -> f64 {
        self.grads
            .iter()
            .enumerate()
            .map(|(i, g)| {
                if i == L1_CELLS {
                    self.cells_sq
                } else {
                    crate::adam::sum_squares(g)
                }
            })
            .sum::<f64>()
            .sqrt()
    }

    /// The forward and backward pass of one batch, by hand (the golden test checks every
    /// gradient against PyTorch's autograd), shard by shard ([`SHARDS`]): the statistics (all
    /// but the gradient norm), and the gradients in `grads`.
    fn backward(&mut self, items: &[Item], chains: &[Chain]) -> Result<UpdateStats> {
        if items.is_empty() {
            return Err(AgentError::Invalid(
                "an update needs at least one item".into(),
            ));
        }
        if self.config.smdp && !chains.is_empty() {
            return Err(AgentError::Invalid(
                "the high level relabels nothing: no chains to relabel for".into(),
            ));
        }
        let shards = SHARDS.min(items.len());
        let per = items.len().div_ceil(shards);
        let mut work = std::mem::take(&mut self.work);
        for (k, w) in work.iter_mut().take(shards).enumerate() {
            let lo = k * per;
            let hi = (lo + per).min(items.len());
            w.prepare(
                &self.spec,
                &self.config,
                &items[lo..hi],
                lo,
                chains,
                self.updates,
            );
        }
        let online = self.online();
        let result = (|| {
            // One set of online projections, of the pairs every shard's s and s' hold.
            let idx: Vec<&[u32]> = work[..shards]
                .iter()
                .flat_map(|w| [&w.idx_s[..], &w.idx_n[..]])
                .collect();
            self.want_projections(&online, &idx)?;
            if self.target_proj.is_none() {
                self.target_proj = Some(self.target.host_projections()?);
            }
            let shared = Shared {
                spec: self.spec,
                config: self.config,
                online: &online,
                target: &self.target,
                proj: &self.proj,
                target_proj: self.target_proj.as_deref().expect("just computed"),
                rows: work[..shards].iter().map(|w| w.rows.len()).sum(),
            };
            let slice = |lo: usize| &items[lo..(lo + per).min(items.len())];
            match &mut work[..shards] {
                [a, b] if self.threads > 1 => std::thread::scope(|scope| {
                    let (ia, ib) = (slice(a.lo), slice(b.lo));
                    let other = scope.spawn(|| b.compute(ib, &shared));
                    let first = a.compute(ia, &shared);
                    let second = other
                        .join()
                        .map_err(|_| AgentError::Invalid("a shard's thread panicked".into()))?;
                    Ok(vec![first?, second?])
                }),
                all => all
                    .iter_mut()
                    .map(|w| {
                        let items = slice(w.lo);
                        w.compute(items, &shared)
                    })
                    .collect(),
            }
        })();
        self.work = work;
        let parts = result?;
        self.merge(shards)?;
        let mut stats = UpdateStats {
            rows: 0,
            td_abs: Vec::with_capacity(items.len()),
            ..Default::default()
        };
        for p in parts {
            stats.rows += p.rows;
            stats.loss += p.loss;
            stats.mean_q += p.mean_q;
            stats.handovers += p.handovers;
            stats.td_abs.extend(p.td_abs);
            stats.targets.extend(p.targets);
        }
        Ok(stats)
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
}

/// Adam's step for one parameter, run inside its tensor's storage (no copy in or out).
struct AdamInPlace<'a> {
    adam: RefCell<&'a mut Adam>,
    i: usize,
    g: &'a [f32],
    k: StepConstants,
}

impl InplaceOp1 for AdamInPlace<'_> {
    fn name(&self) -> &'static str {
        "adam"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> candle_core::Result<()> {
        let (start, end) = layout
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("Adam needs a contiguous parameter".into()))?;
        match storage {
            CpuStorage::F32(p) => {
                self.adam
                    .borrow_mut()
                    .update(self.i, &mut p[start..end], self.g, self.k);
                Ok(())
            }
            _ => Err(candle_core::Error::Msg(
                "Adam runs on f32 parameters".into(),
            )),
        }
    }
}

/// The chains item `i` of a batch trains on at update `update`: its own without `chains`,
/// else its own and those drawn ([`sample_chains`]) or all of `chains`.
fn row_chains(
    config: &LearnerConfig,
    it: &Item,
    i: usize,
    chains: &[Chain],
    update: u64,
) -> Vec<Chain> {
    if chains.is_empty() {
        vec![it.chain]
    } else if (1..chains.len()).contains(&config.relabel_sample) {
        let finished = if config.relabel_handovers {
            succeeded(&it.skill_rewards, config.rho)
        } else {
            0
        };
        sample_chains(
            it.chain,
            chains,
            config.relabel_sample,
            config.relabel_singles,
            finished,
            update,
            i,
        )
    } else {
        chains.to_vec()
    }
}

/// The skills whose reward passed ρ on this transition, as a bit mask.
fn succeeded(skill_rewards: &[f32], rho: f64) -> u32 {
    skill_rewards
        .iter()
        .take(32)
        .enumerate()
        .filter(|(_, &r)| r as f64 > rho)
        .fold(0, |m, (g, _)| m | 1 << g)
}

/// The item's own chain and `m` − 1 others of `chains`, drawn without replacement by a stream
/// fixed by (update, item): an update repeats exactly, and nothing needs checkpointing. With
/// `singles`, every single-skill chain of `chains` comes first after the own one, and the
/// `m` − 1 others are drawn from the rest. Every higher-order chain whose first skill is in
/// `finished` (a bit mask) is taken before the draw, as one of the `m` − 1 (all of them, even
/// when they are more).
fn sample_chains(
    own: Chain,
    chains: &[Chain],
    m: usize,
    singles: bool,
    finished: u32,
    update: u64,
    item: usize,
) -> Vec<Chain> {
    let mut rng = sim::Rng::derived(update ^ 0x5A_3D_1E, item as u64);
    let mut out = vec![own];
    if singles {
        out.extend(
            chains
                .iter()
                .copied()
                .filter(|c| c.order() == 1 && *c != own),
        );
    }
    let target = out.len() + m.saturating_sub(1);
    if finished != 0 {
        out.extend(
            chains
                .iter()
                .copied()
                .filter(|c| c.order() > 1 && finished >> c.first() & 1 == 1 && *c != own),
        );
    }
    let mut rest: Vec<Chain> = chains
        .iter()
        .copied()
        .filter(|c| !out.contains(c))
        .collect();
    while out.len() < target && !rest.is_empty() {
        out.push(rest.swap_remove(rng.below(rest.len())));
    }
    out
}

fn deep_copy(p: &Params) -> Result<Params> {
    Ok(Params {
        spec: p.spec,
        tensors: p
            .tensors
            .iter()
            .map(|t| t.copy())
            .collect::<candle_core::Result<_>>()?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `regress` takes the mean squared error over every action of every row (checked against
    /// a forward of its own), and its steps fit a fixed batch: two observations, three rows.
    #[test]
    fn regression_fits_fixed_targets() {
        let config = sim::EnvConfig::new(sim::Task::parse(sim::Domain::Crafting, "wood").unwrap());
        let spec = Spec::new(&config, 2, 3, 16).unwrap();
        let mut learner = Learner::new(
            spec,
            LearnerConfig {
                adam: AdamConfig {
                    lr: 1e-3,
                    ..Default::default()
                },
                ..Default::default()
            },
            3,
        )
        .unwrap();
        let mut rng = sim::Rng::new(5);
        let obs: Vec<Vec<u8>> = (0..2)
            .map(|_| {
                (0..spec.obs_len())
                    .map(|i| {
                        if i < spec.cells {
                            rng.below(crate::spec::NUM_OBJECTS) as u8
                        } else {
                            rng.below(2) as u8
                        }
                    })
                    .collect()
            })
            .collect();
        let (a, b) = (
            [Chain::single(0), Chain::new(&[0, 1]).unwrap()],
            [Chain::new(&[1, 2]).unwrap()],
        );
        let items: [(&[u8], &[Chain]); 2] = [(&obs[0], &a), (&obs[1], &b)];
        let targets: Vec<f32> = (0..3 * spec.actions)
            .map(|_| rng.unit_f64() as f32)
            .collect();
        let mut rows = Rows::default();
        for (o, chains) in items {
            for c in chains {
                rows.push(&spec, o, c);
            }
        }
        let q = net::q_rows(&learner.online(), &rows).unwrap();
        let want: f64 = q
            .values
            .iter()
            .zip(&targets)
            .map(|(q, y)| ((q - y) as f64).powi(2))
            .sum::<f64>()
            / targets.len() as f64;
        let first = learner.regress(&items, &targets).unwrap();
        assert!(
            (first - want).abs() <= 1e-6 * want.max(1.0),
            "loss {first}, by a forward {want}"
        );
        let mut last = first;
        for _ in 0..300 {
            last = learner.regress(&items, &targets).unwrap();
        }
        assert!(last < first / 20.0, "loss {first} -> {last}");
        assert_eq!(learner.updates, 301);
        assert!(
            learner.regress(&items, &targets[1..]).is_err(),
            "a target short"
        );
        assert!(
            learner.regress(&[(&obs[0], &[])], &[]).is_err(),
            "an item without a chain"
        );
    }

    /// With the object set encoder, the rows of one observation share its objects and differ
    /// in their chain: a regression's gradients over rows grouped by observation are candle
    /// autograd's through `Params::forward` on the same rows written out one by one.
    #[test]
    fn the_object_encoders_grouped_gradients_match_candle_autograd() {
        let config = sim::EnvConfig::new(sim::Task::parse(sim::Domain::Crafting, "wood").unwrap());
        let spec = Spec::new(&config, 2, 3, 16)
            .unwrap()
            .with_view(crate::spec::View::EgocentricSectors)
            .with_objects(6);
        for spec in [
            spec,
            spec.with_object_layers(2).with_positions(false),
            spec.with_object_layers(2)
                .with_positions(false)
                .with_object_local(true),
        ] {
            grouped_gradients_against_candle(spec);
        }
    }

    /// One regression step's gradients (`Learner::regress`) against candle autograd of the
    /// mean squared error of `Params::forward` on the same rows written out.
    fn grouped_gradients_against_candle(spec: Spec) {
        let mut learner = Learner::new(spec, LearnerConfig::default(), 4).unwrap();
        let mut rng = sim::Rng::new(6);
        // Empty cells and objects of four kinds, the agent somewhere.
        let mut obs: Vec<Vec<u8>> = (0..3)
            .map(|_| {
                (0..spec.obs_len())
                    .map(|i| {
                        if i < spec.grid_cells() {
                            [1, 1, 4, 5, 6, 8][rng.below(6)]
                        } else {
                            rng.below(2) as u8
                        }
                    })
                    .collect()
            })
            .collect();
        for o in &mut obs {
            o[rng.below(spec.grid_cells())] = sim::OBS_AGENT;
        }
        let chains = [
            Chain::single(0),
            Chain::new(&[0, 3]).unwrap(),
            Chain::new(&[2, 4]).unwrap(),
        ];
        let items: [(&[u8], &[Chain]); 3] = [
            (&obs[0], &chains),
            (&obs[1], &chains[1..]),
            (&obs[2], &chains[..1]),
        ];
        let mut rows = Rows::default();
        for (o, cs) in items {
            for c in cs {
                rows.push(&spec, o, c);
            }
        }
        let targets: Vec<f32> = (0..rows.n * spec.actions)
            .map(|_| rng.unit_f64() as f32)
            .collect();
        let vars = net::vars(&learner.online_copy().unwrap()).unwrap();
        let (cells, extra) = rows.tensors(&spec).unwrap();
        let q = params_of(&spec, &vars).forward(&cells, &extra).unwrap();
        let y = candle_core::Tensor::from_slice(&targets, q.shape(), &candle_core::Device::Cpu)
            .unwrap();
        let store = (q - y)
            .unwrap()
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap()
            .backward()
            .unwrap();
        learner.regress(&items, &targets).unwrap();
        for (i, name) in net::names(&spec).iter().enumerate() {
            let got = &learner.grads[i];
            let Some(want) = store.get(vars[i].as_tensor()) else {
                assert!(
                    !spec.positions && (i == net::EMBED || i == net::L1_CELLS),
                    "d/d {name}: no gradient from candle"
                );
                assert!(
                    got.iter().all(|&g| g == 0.0),
                    "d/d {name}: off the graph, yet the learner moves it"
                );
                continue;
            };
            let want = want.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(got.len(), want.len(), "{name}");
            for (j, (g, w)) in got.iter().zip(&want).enumerate() {
                assert!(
                    (g - w).abs() <= 1e-5 + 1e-3 * w.abs(),
                    "d/d {name}[{j}]: learner {g}, candle {w}"
                );
            }
        }
        assert!(
            learner.grads[net::OBJ_NAMES.start + 2]
                .iter()
                .any(|&g| g != 0.0),
            "the pooled units reach the first layer"
        );
    }

    /// Observations of an 8×8 Crafting grid: empty cells and objects of four kinds, the agent
    /// somewhere.
    fn crafting_obs(spec: &Spec, n: usize, rng: &mut sim::Rng) -> Vec<Vec<u8>> {
        (0..n)
            .map(|_| {
                let mut o: Vec<u8> = (0..spec.obs_len())
                    .map(|i| {
                        if i < spec.grid_cells() {
                            [1, 1, 1, 4, 5, 6, 8][rng.below(7)]
                        } else {
                            rng.below(2) as u8
                        }
                    })
                    .collect();
                o[rng.below(spec.grid_cells())] = sim::OBS_AGENT;
                o
            })
            .collect()
    }

    /// A batch's items are cut in shards whose gradients are summed: with one row an item
    /// (no relabelling), the batch's gradients are the mean of each item's alone, for the
    /// object set encoder and the per-position network; and an update gives the same weights,
    /// to the bit, whether its shards run on one thread or two.
    #[test]
    fn shards_sum_to_the_batchs_gradients_on_one_thread_or_two() {
        let config = sim::EnvConfig::new(sim::Task::parse(sim::Domain::Crafting, "wood").unwrap());
        let base = Spec::new(&config, 2, 3, 16)
            .unwrap()
            .with_view(crate::spec::View::EgocentricSectors);
        let chains = [
            Chain::single(0),
            Chain::single(2),
            Chain::new(&[0, 3]).unwrap(),
            Chain::new(&[2, 4]).unwrap(),
        ];
        for spec in [
            base,
            base.with_objects(6)
                .with_object_layers(2)
                .with_positions(false)
                .with_object_local(true),
        ] {
            let mut rng = sim::Rng::new(11);
            let obs = crafting_obs(&spec, 10, &mut rng);
            let items: Vec<Item> = (0..5)
                .map(|i| {
                    let mut rewards = [0f32; sim::MAX_SKILLS];
                    rewards[i % 3] = if i == 3 { 1.0 } else { 0.01 };
                    Item {
                        s_next: &obs[2 * i + 1],
                        weight: 0.5 + 0.1 * i as f32,
                        ..Item::skill_step(&obs[2 * i], (i % 7) as u8, rewards, chains[i % 4])
                    }
                })
                .collect();
            let config = LearnerConfig {
                rho: 0.5,
                form: RewardForm::NextState,
                ..Default::default()
            };
            let mut learner = Learner::new(spec, config, 3).unwrap();
            let (stats, batch) = learner.gradients(&items, &[]).unwrap();
            assert_eq!(stats.rows, 5);
            let mut mean: Vec<Vec<f32>> = batch.iter().map(|g| vec![0.0; g.len()]).collect();
            for it in &items {
                let (_, one) = learner.gradients(std::slice::from_ref(it), &[]).unwrap();
                for (m, g) in mean.iter_mut().zip(&one) {
                    for (m, g) in m.iter_mut().zip(g) {
                        *m += g / items.len() as f32;
                    }
                }
            }
            for (name, (got, want)) in net::names(&spec).iter().zip(batch.iter().zip(&mean)) {
                for (j, (g, w)) in got.iter().zip(want).enumerate() {
                    assert!(
                        (g - w).abs() <= 1e-6 + 1e-4 * w.abs(),
                        "d/d {name}[{j}]: batch {g}, mean of items {w}"
                    );
                }
            }
            assert!(
                batch[net::L2_W].iter().any(|&g| g != 0.0),
                "the batch moves the network"
            );
            let mut one = Learner::new(
                spec,
                LearnerConfig {
                    relabel_sample: 3,
                    ..config
                },
                3,
            )
            .unwrap();
            let mut two = Learner::new(
                spec,
                LearnerConfig {
                    relabel_sample: 3,
                    ..config
                },
                3,
            )
            .unwrap();
            two.set_threads(2);
            for _ in 0..3 {
                let (a, b) = (
                    one.update(&items, &chains).unwrap(),
                    two.update(&items, &chains).unwrap(),
                );
                assert_eq!(a, b, "the statistics on one thread and two");
            }
            assert_eq!(
                one.flat_weights(),
                two.flat_weights(),
                "the weights on one thread and two"
            );
        }
    }

    #[test]
    fn sampled_relabelling_takes_the_own_chain_and_distinct_others_repeatably() {
        let chains: Vec<Chain> = (0..6)
            .map(Chain::single)
            .chain([Chain::new(&[0, 3]).unwrap(), Chain::new(&[1, 4]).unwrap()])
            .collect();
        let own = Chain::new(&[0, 3]).unwrap();
        let picked = sample_chains(own, &chains, 4, false, 0, 17, 2);
        assert_eq!(picked.len(), 4);
        assert_eq!(picked[0], own);
        let mut distinct = picked.clone();
        distinct.sort();
        distinct.dedup();
        assert_eq!(distinct.len(), 4, "{picked:?}");
        assert!(picked.iter().all(|c| chains.contains(c)));
        assert_eq!(
            picked,
            sample_chains(own, &chains, 4, false, 0, 17, 2),
            "fixed by (update, item)"
        );
        let draws: std::collections::BTreeSet<Vec<Chain>> = (0..50)
            .map(|u| sample_chains(own, &chains, 4, false, 0, u, 2))
            .collect();
        // With the singles: the own pair, all six singles, and one other pair.
        let with = sample_chains(own, &chains, 2, true, 0, 17, 2);
        assert_eq!(with.len(), 8, "{with:?}");
        assert_eq!(with[0], own);
        assert!((0..6).all(|g| with.contains(&Chain::single(g))), "{with:?}");
        assert_eq!(
            with.iter().filter(|c| c.order() == 2).count(),
            2,
            "the own pair and one drawn: {with:?}"
        );
        assert!(draws.len() > 10, "drawn afresh every update");
        // An update over these items trains 4 rows per item, not 8.
        let config = sim::EnvConfig::new(sim::Task::parse(sim::Domain::Crafting, "wood").unwrap());
        let spec = Spec::new(&config, 2, 2, 8).unwrap();
        let mut learner = Learner::new(
            spec,
            LearnerConfig {
                relabel_sample: 4,
                ..Default::default()
            },
            1,
        )
        .unwrap();
        let obs = vec![1u8; spec.obs_len()];
        let item = Item::skill_step(&obs, 2, [0.0; 6], own);
        assert_eq!(
            learner.update(&[item, item, item], &chains).unwrap().rows,
            12
        );
        learner.config.relabel_sample = 0;
        assert_eq!(
            learner.update(&[item, item, item], &chains).unwrap().rows,
            24
        );
    }

    #[test]
    fn a_finished_skill_takes_every_pair_it_starts_before_the_draw() {
        let pair = |a, b| Chain::new(&[a, b]).unwrap();
        let chains: Vec<Chain> = (0..6)
            .map(Chain::single)
            .chain([pair(0, 3), pair(0, 4), pair(1, 4)])
            .collect();
        let own = Chain::single(0);
        assert_eq!(
            succeeded(&[1.0, 0.025, 0.0, 1.0, 0.0, 0.0], 0.5),
            0b1001,
            "the bonus is no success"
        );
        // Two hand-over pairs for one draw: both, nothing drawn.
        let with = sample_chains(own, &chains, 2, true, 0b1, 17, 2);
        assert_eq!(with.len(), 8, "{with:?}");
        assert!(
            with.contains(&pair(0, 3)) && with.contains(&pair(0, 4)) && !with.contains(&pair(1, 4)),
            "{with:?}"
        );
        // They count among the draws: three draws, two taken, one drawn from the rest.
        let with = sample_chains(own, &chains, 4, true, 0b1, 17, 2);
        assert_eq!(with.len(), 9, "{with:?}");
        assert!(with.contains(&pair(1, 4)), "{with:?}");
        // Without a finished skill the draw is as before.
        assert_eq!(sample_chains(own, &chains, 2, true, 0, 5, 1).len(), 7);
        // Through an update: a wood success trains both wood pairs' hand-overs.
        let config = sim::EnvConfig::new(sim::Task::parse(sim::Domain::Crafting, "wood").unwrap());
        let spec = Spec::new(&config, 2, 2, 8).unwrap();
        let lc = LearnerConfig {
            relabel_sample: 2,
            relabel_singles: true,
            relabel_handovers: true,
            rho: 0.5,
            ..Default::default()
        };
        let mut learner = Learner::new(spec, lc, 1).unwrap();
        let obs = vec![1u8; spec.obs_len()];
        let mut item = Item::skill_step(&obs, 2, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0], own);
        assert_eq!(learner.update(&[item], &chains).unwrap().rows, 8);
        item.skill_rewards[0] = 0.025;
        assert_eq!(learner.update(&[item], &chains).unwrap().rows, 7);
    }
}
