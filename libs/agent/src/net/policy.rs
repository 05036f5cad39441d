//! The acting side: the executor's and planner's policy.

use super::*;

/// The acting side: greedy or ε-greedy actions for a batch of K environments in one forward.
pub struct Policy {
    pub params: Params,
    pub version: u64,
    rows: Rows,
    /// The first layer's projections of these weights, computed at the first forward.
    proj: Option<Vec<f32>>,
    /// Boltzmann exploration: where ε draws no uniform action, the action is drawn among the
    /// open ones with probability ∝ exp(ψ/τ) instead of taken greedily (0: greedy). Near-ties,
    /// such as two targets of a first skill that cost about the same, are then tried about
    /// equally, and actions a step worse (ψ lower by ~0.05 at γ = 0.9) rarely at τ = 0.01.
    pub temperature: f32,
}

impl Policy {
    pub fn new(params: Params, version: u64) -> Policy {
        Policy { params, version, rows: Rows::default(), proj: None, temperature: 0.0 }
    }

    /// One action per (observation, chain); with probability `epsilon` a uniform one.
    pub fn act(&mut self, batch: &[(&[u8], crate::Chain)], epsilon: f64, rng: &mut Rng, out: &mut Vec<u8>) -> Result<()> {
        self.act_masked(batch, &[], epsilon, rng, out)
    }

    /// As [`Policy::act`], never choosing an action whose bit is set in the row's mask (`masks`
    /// shorter than the batch: no mask for the rest; a mask of every action: no mask).
    pub fn act_masked(&mut self, batch: &[(&[u8], crate::Chain)], masks: &[u64], epsilon: f64, rng: &mut Rng, out: &mut Vec<u8>) -> Result<()> {
        out.clear();
        let Some(q) = self.q(batch)? else { return Ok(()) };
        for (j, row) in q.rows().enumerate() {
            let mask = masks.get(j).copied().unwrap_or(0);
            let a = if epsilon > 0.0 && rng.chance(epsilon) {
                uniform_open(q.actions, mask, rng)
            } else if self.temperature > 0.0 {
                softmax_open(row, mask, self.temperature, rng)
            } else {
                argmax_open(row, mask)
            };
            out.push(a as u8);
        }
        Ok(())
    }

    /// The greedy value max_a ψ(s, a, chain) of each (observation, chain).
    pub fn values(&mut self, batch: &[(&[u8], crate::Chain)]) -> Result<Vec<f32>> {
        let Some(q) = self.q(batch)? else { return Ok(Vec::new()) };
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
        let pre = self.params.first_layer_host(self.proj.as_deref().expect("just computed"), &self.rows.cells, None, &self.rows.extra)?;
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
    open_actions(q.len(), mask).fold(None, |best: Option<usize>, a| if best.is_none_or(|b| q[a] > q[b]) { Some(a) } else { best }).unwrap_or(0)
}

/// A draw among [`open_actions`] with probability ∝ exp(q/τ).
pub fn softmax_open(q: &[f32], mask: u64, temperature: f32, rng: &mut Rng) -> usize {
    let open = open_actions(q.len(), mask);
    let top = open.clone().map(|a| q[a]).fold(f32::NEG_INFINITY, f32::max);
    let weight = |a: usize| (((q[a] - top) / temperature) as f64).exp();
    let mut u = rng.unit_f64() * open.clone().map(weight).sum::<f64>();
    for a in open.clone() {
        u -= weight(a);
        if u < 0.0 {
            return a;
        }
    }
    argmax_open(q, mask)
}

/// A uniform draw among [`open_actions`].
pub fn uniform_open(n: usize, mask: u64, rng: &mut Rng) -> usize {
    let open = open_actions(n, mask);
    let k = rng.below(open.clone().count());
    open.clone().nth(k).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Boltzmann draws follow exp(ψ/τ) among the open actions: two near-tied actions are
    /// drawn about equally, one 0.05 lower about e⁻⁵ as often at τ = 0.01, and a masked one
    /// never; a large τ is near uniform.
    #[test]
    fn softmax_draws_follow_the_values_among_the_open_actions() {
        let q = [0.50f32, 0.49, 0.45, 0.60];
        let mut rng = Rng::new(3);
        let n = 200_000;
        let mut counts = [0usize; 4];
        for _ in 0..n {
            counts[softmax_open(&q, 1 << 3, 0.01, &mut rng)] += 1;
        }
        assert_eq!(counts[3], 0, "masked: {counts:?}");
        let want = [1.0, (-1.0f64).exp(), (-5.0f64).exp()];
        let total: f64 = want.iter().sum();
        for a in 0..3 {
            let p = counts[a] as f64 / n as f64;
            assert!((p - want[a] / total).abs() < 0.005, "action {a}: {p} against {}: {counts:?}", want[a] / total);
        }
        let mut counts = [0usize; 4];
        for _ in 0..n {
            counts[softmax_open(&q, 0, 100.0, &mut rng)] += 1;
        }
        assert!(counts.iter().all(|&c| (c as f64 / n as f64 - 0.25).abs() < 0.01), "{counts:?}");
    }
}
