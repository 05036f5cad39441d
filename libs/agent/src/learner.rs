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
    rows_s: Rows,
    rows_n: Rows,
    rows_t: Rows,
    /// The gradients of the last backward pass (NAMES order), and Σ d(l1.cells)², formed with it.
    grads: Vec<Vec<f32>>,
    cells_sq: f64,
    /// What the object set encoder's backward needs of the last `first_layer` (None without an
    /// encoder).
    objects_out: Option<net::ObjectsKept>,
}

struct Row {
    item: usize,
    base: Base,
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
            rows_s: Rows::default(),
            rows_n: Rows::default(),
            rows_t: Rows::default(),
            grads: sizes.iter().map(|&n| vec![0.0; n]).collect(),
            cells_sq: 0.0,
            objects_out: None,
            proj: vec![0.0; spec.projection_rows() * spec.hidden],
            want: vec![false; spec.projection_rows()],
        })
    }

    /// The online network's current values. The tensors are shared with the learner, whose
    /// updates change them in place: an actor that must hold one version takes
    /// [`Learner::online_copy`].
    pub fn online(&self) -> Params {
        params_of(&self.spec, &self.vars)
    }

    /// The share of a pending row's first-skill bonus its reward keeps: all of it with
    /// `pending_bonus`, none (the paper's eq. 1) without.
    fn pending_bonus(&self) -> f32 {
        if self.config.pending_bonus {
            1.0
        } else {
            0.0
        }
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
    /// norm), then the target sync when one is due.
    fn apply(&mut self, grad_norm: f64) -> Result<()> {
        let k = self
            .adam
            .begin_step(clip_scale(grad_norm, self.config.grad_clip));
        for (i, (var, g)) in self.vars.iter().zip(&self.grads).enumerate() {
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
        self.rows_s.clear();
        let (mut idx, mut group) = (Vec::with_capacity(items.len() * spec.cells), Vec::new());
        for (i, (obs, chains)) in items.iter().enumerate() {
            let Some((head, rest)) = chains.split_first() else {
                return Err(AgentError::Invalid(format!(
                    "item {i} has no chain to regress"
                )));
            };
            let first = self.rows_s.n;
            spec.encode(obs, head, &mut idx, &mut self.rows_s.extra);
            self.rows_s.n += 1;
            group.push(i);
            for chain in rest {
                self.rows_s.push_like(&spec, first, chain);
                group.push(i);
            }
        }
        let (n_rows, n_actions) = (self.rows_s.n, spec.actions);
        if n_rows == 0 || targets.len() != n_rows * n_actions {
            return Err(AgentError::Invalid(format!(
                "{} targets for {n_rows} rows of {n_actions} actions",
                targets.len()
            )));
        }
        let online = self.online();
        let pre = self.first_layer(&online, &idx, &[], &group)?;
        let act = online.forward_host(pre, n_rows)?;
        let n = targets.len() as f32;
        let mut g = vec![0f32; targets.len()];
        let mut loss = 0.0;
        for ((g, &q), &y) in g.iter_mut().zip(&act.q.values).zip(targets) {
            loss += ((q - y) * (q - y) / n) as f64;
            *g = 2.0 * (q - y) / n;
        }
        self.backprop(&online, &act, &g, &group, &idx, items.len())?;
        self.apply(self.grad_norm())?;
        Ok(loss)
    }

    /// The online network's first layer for the rows of `rows_s` (`group`: each row's item) over
    /// the items' cells `idx`, with the projections of the (position, object) pairs `idx` and
    /// `also` hold.
    fn first_layer(
        &mut self,
        online: &Params,
        idx: &[u32],
        also: &[u32],
        group: &[usize],
    ) -> Result<Vec<f32>> {
        if self.spec.positions {
            let rows_p = self.want.len();
            let clamp = |r: &u32| (*r as usize).min(rows_p - 1);
            for r in idx.iter().chain(also) {
                self.want[clamp(r)] = true;
            }
            online.host_projections_into(Some(&self.want), &mut self.proj)?;
            for r in idx.iter().chain(also) {
                self.want[clamp(r)] = false;
            }
        }
        let (pre, objects) =
            online.first_layer_kept(&self.proj, idx, Some(group), &self.rows_s.extra)?;
        self.objects_out = objects;
        Ok(pre)
    }

    /// The gradients of every parameter into `grads` from dL/dψ `g` of the rows `group`, whose
    /// items' cells are `idx`: the layers above the first by hand, then the first layer's dense
    /// part and the object set encoder's per row, and its cells' part with the rows of an item
    /// added up (they reach `l1.cells` and `embed` through its cells).
    fn backprop(
        &mut self,
        online: &Params,
        act: &net::Activations,
        g: &[f32],
        group: &[usize],
        idx: &[u32],
        items: usize,
    ) -> Result<()> {
        let spec = self.spec;
        let (c, h) = (spec.cells, spec.hidden);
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
        // gradients come through the graph `first_layer` kept of these rows.
        if let Some(kept) = self.objects_out.take() {
            online.object_grads_of(&kept, &d_pre, &mut self.grads)?;
        }
        let mut d_item = vec![0f32; items * h];
        for (j, &i) in group.iter().enumerate() {
            for (a, &b) in d_item[i * h..(i + 1) * h]
                .iter_mut()
                .zip(&d_pre[j * h..(j + 1) * h])
            {
                *a += b;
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
        self.cells_sq = net::with_values(&self.vars[EMBED], |e| {
            net::with_values(&self.vars[L1_CELLS], |w1| {
                net::first_layer_grads(&d_item, idx, e, w1, c, spec.embed, h, d_cells, d_embed)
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
    /// gradient against PyTorch's autograd): the statistics (all but the gradient norm), and
    /// the gradients in `grads`.
    fn backward(&mut self, items: &[Item], chains: &[Chain]) -> Result<UpdateStats> {
        let spec = self.spec;
        let c = spec.cells;
        let (form, rho, gamma) = (self.config.form, self.config.rho, self.config.gamma);
        self.rows_s.clear();
        self.rows_n.clear();
        self.rows_t.clear();
        // The rows of one item share their cells, whatever the chain: its gathers (idx_s and
        // idx_n, one row of indices per item) are computed once for all of them.
        let mut rows = Vec::new();
        let mut handovers = Vec::new();
        let (mut idx_s, mut idx_n) = (
            Vec::with_capacity(items.len() * c),
            Vec::with_capacity(items.len() * c),
        );
        let smdp = self.config.smdp;
        if smdp && !chains.is_empty() {
            return Err(AgentError::Invalid(
                "the high level relabels nothing: no chains to relabel for".into(),
            ));
        }
        for (i, it) in items.iter().enumerate() {
            let own = [it.chain];
            let sampled;
            let row_chains = if chains.is_empty() {
                &own[..]
            } else if (1..chains.len()).contains(&self.config.relabel_sample) {
                let finished = if self.config.relabel_handovers {
                    succeeded(&it.skill_rewards, rho)
                } else {
                    0
                };
                sampled = sample_chains(
                    it.chain,
                    chains,
                    self.config.relabel_sample,
                    self.config.relabel_singles,
                    finished,
                    self.updates,
                    i,
                );
                &sampled[..]
            } else {
                chains
            };
            // Each observation is encoded once: its cells into the item's gather indices, its
            // dense inputs into the first row; the item's other rows copy them under their chain.
            let (first_s, first_n) = (self.rows_s.n, self.rows_n.n);
            spec.encode(it.s, &row_chains[0], &mut idx_s, &mut self.rows_s.extra);
            spec.encode(
                it.s_next,
                &row_chains[0],
                &mut idx_n,
                &mut self.rows_n.extra,
            );
            self.rows_s.n += 1;
            self.rows_n.n += 1;
            for (r, chain) in row_chains.iter().enumerate() {
                if r > 0 {
                    self.rows_s.push_like(&spec, first_s, chain);
                    self.rows_n.push_like(&spec, first_n, chain);
                }
                let bonus = self.pending_bonus();
                let b = if smdp {
                    Base::Plain {
                        reward: it.reward,
                        terminal: it.terminated,
                    }
                } else {
                    base(chain, &it.skill_rewards, rho, bonus)
                };
                if let Base::Handover { rest } = b {
                    handovers.push((i, rest, first_s, first_n));
                }
                rows.push(Row { item: i, base: b });
            }
        }
        if rows.is_empty() {
            return Err(AgentError::Invalid(
                "an update needs at least one item".into(),
            ));
        }
        let n_rows = rows.len();
        let group: Vec<usize> = rows.iter().map(|r| r.item).collect();
        // ψ̄ on s' for every row, then on the hand-over rows (s' or, in the paper's form, s).
        self.rows_t.extra.extend_from_slice(&self.rows_n.extra);
        self.rows_t.n = self.rows_n.n;
        let (mut idx_t, mut group_t) = (idx_n.clone(), group.clone());
        let mut s_group: Vec<Option<usize>> = vec![None; items.len()];
        for &(i, rest, row_s, row_n) in &handovers {
            if form == RewardForm::Paper {
                self.rows_t.push_from(&spec, &self.rows_s, row_s, &rest);
            } else {
                self.rows_t.push_from(&spec, &self.rows_n, row_n, &rest);
            }
            group_t.push(if form == RewardForm::Paper {
                *s_group[i].get_or_insert_with(|| {
                    idx_t.extend_from_slice(&idx_s[i * c..(i + 1) * c]);
                    idx_t.len() / c - 1
                })
            } else {
                i
            });
        }
        let online = self.online();
        // One set of online projections, of the pairs s and s' hold, serves both.
        let g_s = self.first_layer(&online, &idx_s, &idx_n, &group)?;
        let g_n = online.first_layer_host(&self.proj, &idx_n, Some(&group), &self.rows_n.extra)?;
        if self.target_proj.is_none() {
            self.target_proj = Some(self.target.host_projections()?);
        }
        let g_t = self.target.first_layer_host(
            self.target_proj.as_ref().expect("just computed"),
            &idx_t,
            Some(&group_t),
            &self.rows_t.extra,
        )?;
        let act = online.forward_host(g_s, n_rows)?;
        let q_n = online.q_from_first_layer(g_n, n_rows)?;
        let q_t = self.target.q_from_first_layer(g_t, self.rows_t.n)?;

        let n_actions = spec.actions;
        let mut g = vec![0f32; n_rows * n_actions];
        let mut stats = UpdateStats {
            rows: n_rows,
            td_abs: vec![0.0; items.len()],
            ..Default::default()
        };
        let mut next_handover = n_rows;
        for (j, row) in rows.iter().enumerate() {
            let it = &items[row.item];
            let a = (it.action as usize).min(n_actions - 1);
            let (reward, terminal) = match row.base {
                Base::Plain { reward, terminal } => (reward, terminal),
                Base::Pending { reward } => (reward, false),
                Base::Handover { .. } => {
                    let r = handover_reward(form, q_t.row(next_handover), a, gamma);
                    next_handover += 1;
                    stats.handovers += 1;
                    (r, true)
                }
            };
            let y = if smdp {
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
            stats.targets.push(y);
            let delta = q - y;
            let w = it.weight / n_rows as f32;
            stats.loss += (w * huber(delta)) as f64;
            stats.mean_q += q as f64 / n_rows as f64;
            g[j * n_actions + a] = w * huber_grad(delta);
            stats.td_abs[row.item] = stats.td_abs[row.item].max(delta.abs());
        }
        self.backprop(&online, &act, &g, &group, &idx_s, items.len())?;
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
