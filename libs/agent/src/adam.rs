//! Adam (Kingma & Ba), PyTorch's form, on host vectors: its moments are part of a checkpoint, so
//! a resumed learner continues exactly where it stopped (candle's AdamW cannot save them).

use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Adam {
    pub config: AdamConfig,
    pub t: u64,
    pub m: Vec<Vec<f32>>,
    pub v: Vec<Vec<f32>>,
}

impl Adam {
    pub fn new(config: AdamConfig, sizes: &[usize]) -> Adam {
        Adam {
            config,
            t: 0,
            m: sizes.iter().map(|&n| vec![0.0; n]).collect(),
            v: sizes.iter().map(|&n| vec![0.0; n]).collect(),
        }
    }

    /// One step on every parameter: `grads` scaled by `scale` (gradient-norm clipping).
    pub fn step(&mut self, params: &mut [Vec<f32>], grads: &[Vec<f32>], scale: f32) {
        let k = self.begin_step(scale);
        for (i, (p, g)) in params.iter_mut().zip(grads).enumerate() {
            self.update(i, p, g, k);
        }
    }

    /// Starts a step: counts it and returns its constants for [`Adam::update`], which then
    /// runs once per parameter (the learner updates each in place, in its tensor's storage).
    pub fn begin_step(&mut self, scale: f32) -> StepConstants {
        self.t += 1;
        let c = self.config;
        let bc1 = 1.0 - c.beta1.powi(self.t as i32);
        let bc2 = 1.0 - c.beta2.powi(self.t as i32);
        StepConstants([
            scale,
            c.beta1 as f32,
            c.beta2 as f32,
            (c.lr / bc1) as f32,
            1.0 / bc2.sqrt() as f32,
            c.eps as f32,
        ])
    }

    /// Parameter `i`'s part of the step begun by [`Adam::begin_step`].
    pub fn update(&mut self, i: usize, p: &mut [f32], g: &[f32], k: StepConstants) {
        assert!(
            p.len() == g.len() && p.len() == self.m[i].len(),
            "parameter {i}: {} values, {} gradients, {} moments",
            p.len(),
            g.len(),
            self.m[i].len()
        );
        adam_update(p, g, &mut self.m[i], &mut self.v[i], k.0);
    }
}

/// [scale, β1, β2, lr / bc1, 1/√bc2, ε] of one step.
#[derive(Clone, Copy, Debug)]
pub struct StepConstants([f32; 6]);

/// Moments below this are 0. A parameter whose gradient stays 0 (a cell–object pair that never
/// occurs) has its second moment decay by β2 per step into the subnormal floats after ~64 000
/// updates, where x86 arithmetic is ~100× slower: the learner's updates per second halved in a
/// training run. At 1e-30, √v is 1e-15 against ε = 1e-8, so the update changes by ~1e-7 of
/// itself at most.
const TINY_MOMENT: f32 = 1e-30;
/// Gradients below this are 0 (their square would be subnormal).
const TINY_GRAD: f32 = 1e-15;

/// One parameter's step, compiled for AVX2 + FMA and AVX-512 too (chosen at run time; the
/// dispatch is multiversion's generated unsafe code). `k` = [scale, β1, β2, step, 1/√bc2, ε].
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
fn adam_update(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], k: [f32; 6]) {
    let [scale, b1, b2, step, inv_bc2, eps] = k;
    for (((p, &g), m), v) in p
        .iter_mut()
        .zip(g.iter())
        .zip(m.iter_mut())
        .zip(v.iter_mut())
    {
        let g = flush(g * scale, TINY_GRAD);
        *m = flush(b1 * *m + (1.0 - b1) * g, TINY_MOMENT);
        *v = flush(b2 * *v + (1.0 - b2) * g * g, TINY_MOMENT);
        *p -= step * *m / (v.sqrt() * inv_bc2 + eps);
    }
}

#[inline(always)]
fn flush(x: f32, tiny: f32) -> f32 {
    if x.abs() < tiny {
        0.0
    } else {
        x
    }
}

/// Σ x² in f64, over eight independent lanes so that it vectorises (one running sum is a chain
/// of dependent additions: ~0.4 ms for the paper network's 292k gradients).
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
pub fn sum_squares(x: &[f32]) -> f64 {
    let mut lanes = [0f64; 8];
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for (l, &v) in lanes.iter_mut().zip(c) {
            *l += (v as f64) * (v as f64);
        }
    }
    lanes.iter().sum::<f64>() + rest.iter().map(|&v| (v as f64) * (v as f64)).sum::<f64>()
}

/// The factor that clips a gradient of this L2 norm to `max_norm` (PyTorch's clip_grad_norm_).
pub fn clip_scale(norm: f64, max_norm: f64) -> f32 {
    if max_norm > 0.0 && norm > max_norm {
        (max_norm / (norm + 1e-6)) as f32
    } else {
        1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_steps_match_pytorch() {
        // torch.optim.Adam([p], lr=0.1) on p = [1.0, -2.0] with grads [0.5, -1.0] then [0.1, 0.3]:
        // step 1 moves each coordinate by lr against the sign of its gradient: [0.9, -1.9].
        let mut adam = Adam::new(
            AdamConfig {
                lr: 0.1,
                ..Default::default()
            },
            &[2],
        );
        let mut p = vec![vec![1.0f32, -2.0]];
        adam.step(&mut p, &[vec![0.5, -1.0]], 1.0);
        assert!(
            (p[0][0] - 0.9).abs() < 1e-6 && (p[0][1] + 1.9).abs() < 1e-6,
            "{:?}",
            p
        );
        adam.step(&mut p, &[vec![0.1, 0.3]], 1.0);
        // Step 2 from the bias-corrected moments, written out independently of `step`:
        let m0 = (0.9 * 0.05 + 0.01) / (1.0 - 0.81);
        let v0 = (0.999 * 0.00025 + 0.00001) / (1.0 - 0.998001);
        let expect0 = 0.9 - 0.1 * m0 / (f64::sqrt(v0) + 1e-8);
        assert!(
            (p[0][0] as f64 - expect0).abs() < 1e-5,
            "{} vs {expect0}",
            p[0][0]
        );
    }

    #[test]
    fn moments_of_a_parameter_without_gradient_reach_zero_not_subnormal_floats() {
        let mut adam = Adam::new(AdamConfig::default(), &[1]);
        let mut p = vec![vec![0.5f32]];
        adam.step(&mut p, &[vec![1.0]], 1.0);
        let moved = p[0][0];
        // v decays by 0.999 a step: it would cross into the subnormals after ~70 000 steps.
        for step in 0..100_000 {
            adam.step(&mut p, &[vec![0.0]], 1.0);
            let (m, v) = (adam.m[0][0], adam.v[0][0]);
            assert!(
                !m.is_subnormal() && !v.is_subnormal(),
                "step {step}: m {m:e}, v {v:e}"
            );
        }
        assert_eq!((adam.m[0][0], adam.v[0][0]), (0.0, 0.0));
        assert!(
            p[0][0] < moved,
            "the momentum went on moving the parameter before it vanished"
        );
    }

    #[test]
    fn sum_of_squares_matches_the_plain_sum() {
        let x: Vec<f32> = (0..1003)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.01)
            .collect();
        let plain: f64 = x.iter().map(|&v| (v as f64) * (v as f64)).sum();
        assert!((sum_squares(&x) - plain).abs() < 1e-9 * plain);
    }

    #[test]
    fn clipping_scales_to_the_norm() {
        assert_eq!(clip_scale(5.0, 10.0), 1.0);
        assert!((clip_scale(20.0, 10.0) - 0.5).abs() < 1e-6);
    }
}
