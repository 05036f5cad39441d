//! Encoded rows, the input of a forward pass, and ψ's greedy action.

use candle_core::Tensor;

use super::*;

/// Encoded rows ready for [`Params::forward`].
#[derive(Default)]
pub struct Rows {
    pub cells: Vec<u32>,
    pub extra: Vec<f32>,
    pub n: usize,
}

impl Rows {
    pub fn clear(&mut self) {
        self.cells.clear();
        self.extra.clear();
        self.n = 0;
    }

    pub fn push(&mut self, spec: &Spec, obs: &[u8], chain: &crate::Chain) {
        spec.encode(obs, chain, &mut self.cells, &mut self.extra);
        self.n += 1;
    }

    /// Appends a row of the same observation as `row`'s (one of these rows) under `chain`: its
    /// dense inputs with the chain slots rewritten, and no cells (the learner gathers the
    /// cells once per observation).
    pub fn push_like(&mut self, spec: &Spec, row: usize, chain: &crate::Chain) {
        let e = spec.extra();
        self.extra.extend_from_within(row * e..(row + 1) * e);
        let at = self.extra.len() - e;
        spec.set_chain(&mut self.extra[at..], chain);
        self.n += 1;
    }

    /// Appends the dense inputs of another set's row `row` under `chain` (no cells).
    pub fn push_from(&mut self, spec: &Spec, other: &Rows, row: usize, chain: &crate::Chain) {
        let e = spec.extra();
        self.extra
            .extend_from_slice(&other.extra[row * e..(row + 1) * e]);
        let at = self.extra.len() - e;
        spec.set_chain(&mut self.extra[at..], chain);
        self.n += 1;
    }

    pub fn tensors(&self, spec: &Spec) -> Result<(Tensor, Tensor)> {
        let cells = Tensor::from_slice(&self.cells, self.cells.len(), &Device::Cpu)?;
        let extra = Tensor::from_slice(&self.extra, (self.n, spec.extra()), &Device::Cpu)?;
        Ok((cells, extra))
    }
}

/// Q values of a batch as host rows.
pub fn q_rows(params: &Params, rows: &Rows) -> Result<QRows> {
    if rows.n == 0 {
        return Ok(QRows {
            actions: params.spec.actions,
            values: Vec::new(),
        });
    }
    params.q_from_first_layer(
        params.first_layer_host(&params.host_projections()?, &rows.cells, None, &rows.extra)?,
        rows.n,
    )
}

/// The greedy value of a row of Q-values (−∞ for an empty row).
pub fn max(q: &[f32]) -> f32 {
    q.iter().copied().fold(f32::NEG_INFINITY, f32::max)
}

pub fn argmax(q: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in q.iter().enumerate() {
        if v > q[best] {
            best = i;
        }
    }
    best
}
