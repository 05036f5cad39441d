//! The acting side: the executor's and planner's policy.

use super::*;

/// The acting side: greedy or ε-greedy actions for a batch of K environments in one forward.
pub struct Policy {
    pub params: Params,
    pub version: u64,
    rows: Rows,
    /// The first layer's projections of these weights, computed at the first forward.
    proj: Option<Vec<f32>>,
}

impl Policy {
    pub fn new(params: Params, version: u64) -> Policy {
        Policy {
            params,
            version,
            rows: Rows::default(),
            proj: None,
        }
    }

    /// One action per (observation, chain); with probability `epsilon` a uniform one.
    pub fn act(
        &mut self,
        batch: &[(&[u8], crate::Chain)],
        epsilon: f64,
        rng: &mut Rng,
        out: &mut Vec<u8>,
    ) -> Result<()> {
        self.act_masked(batch, &[], epsilon, rng, out)
    }

    /// As [`Policy::act`], never choosing an action whose bit is set in the row's mask (`masks`
    /// shorter than the batch: no mask for the rest; a mask of every action: no mask).
    pub fn act_masked(
        &mut self,
        batch: &[(&[u8], crate::Chain)],
        masks: &[u64],
        epsilon: f64,
        rng: &mut Rng,
        out: &mut Vec<u8>,
    ) -> Result<()> {
        out.clear();
        let Some(q) = self.q(batch)? else {
            return Ok(());
        };
        for (j, row) in q.rows().enumerate() {
            let mask = masks.get(j).copied().unwrap_or(0);
            let a = if epsilon > 0.0 && rng.chance(epsilon) {
                uniform_open(q.actions, mask, rng)
            } else {
                argmax_open(row, mask)
            };
            out.push(a as u8);
        }
        Ok(())
    }

    /// The greedy value max_a ψ(s, a, chain) of each (observation, chain).
    pub fn values(&mut self, batch: &[(&[u8], crate::Chain)]) -> Result<Vec<f32>> {
        let Some(q) = self.q(batch)? else {
            return Ok(Vec::new());
        };
        Ok(q.rows().map(super::max).collect())
    }

    /// ψ of every action for each (observation, chain) in one forward; None for an empty batch.
    pub(crate) fn q(&mut self, batch: &[(&[u8], crate::Chain)]) -> Result<Option<QRows>> {
        self.rows.clear();
        for (obs, chain) in batch {
            self.rows.push(&self.params.spec, obs, chain);
        }
        if self.rows.n == 0 {
            return Ok(None);
        }
        if self.proj.is_none() {
            self.proj = Some(self.params.host_projections()?);
        }
        let pre = self.params.first_layer_host(
            self.proj.as_deref().expect("just computed"),
            &self.rows.cells,
            None,
            &self.rows.extra,
        )?;
        Ok(Some(self.params.q_from_first_layer(pre, self.rows.n)?))
    }
}

/// The actions of `0..n` whose bit `mask` does not set; every one when it sets them all.
pub fn open_actions(n: usize, mask: u64) -> impl Iterator<Item = usize> + Clone {
    let all = if n >= 64 { u64::MAX } else { (1u64 << n) - 1 };
    let mask = if mask & all == all { 0 } else { mask };
    (0..n).filter(move |&a| a >= 64 || mask & (1 << a) == 0)
}

/// The first action of `q` with the highest value among [`open_actions`] of `mask` (with mask 0,
/// [`super::argmax`]).
pub fn argmax_open(q: &[f32], mask: u64) -> usize {
    open_actions(q.len(), mask)
        .fold(None, |best: Option<usize>, a| {
            if best.is_none_or(|b| q[a] > q[b]) {
                Some(a)
            } else {
                best
            }
        })
        .unwrap_or(0)
}

/// A uniform draw among [`open_actions`].
pub fn uniform_open(n: usize, mask: u64, rng: &mut Rng) -> usize {
    let open = open_actions(n, mask);
    let k = rng.below(open.clone().count());
    open.clone().nth(k).unwrap_or(0)
}
