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
        out.clear();
        let Some(q) = self.q(batch)? else {
            return Ok(());
        };
        for row in q.rows() {
            let a = if epsilon > 0.0 && rng.chance(epsilon) {
                rng.below(q.actions)
            } else {
                super::argmax(row)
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
