//! The SOS relabelling (paper eq. 1, Algorithm 1 lines 20–23) and the double-DQN
//! target, as host arithmetic the learner applies row by row.
//!
//! For a transition relabelled for chain c = g1 → g2 → … → gn:
//! - first order (n = 1): r = r_g1(s, a); the row is terminal when r_g1 > ρ (skill episodes end
//!   when their skill succeeds);
//! - n > 1: r = 1[r_g1 > ρ] · ψ̄(s, a, g2 → … → gn) (the paper's form) or
//!   1[r_g1 > ρ] · γ·max_a' ψ̄(s', a', g2 → … → gn) (the next-state variant), terminal when
//!   r_g1 > ρ. The rest of the chain is itself valued by the same network, trained by the same
//!   rule one order lower: n-th order by recursion.
//!
//! Truncation never makes a row terminal (the episode could have continued).

use crate::spec::Chain;

pub use config::RewardForm;

/// What a row's reward is before any network is asked.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Base {
    /// A first-order row: the skill's own reward.
    Plain { reward: f32, terminal: bool },
    /// A higher-order row whose first skill did not succeed: not terminal; reward 0 (the
    /// paper's eq. 1), or with `pending_bonus` (a share of) the first skill's reward below ρ
    /// (its shaping).
    Pending { reward: f32 },
    /// A higher-order row whose first skill succeeded: reward from ψ̄(·, ·, rest), terminal.
    Handover { rest: Chain },
}

/// Classifies a row of chain `chain` for a transition with these per-skill rewards. A pending
/// row keeps `pending_bonus` × its first skill's reward (0: the paper's eq. 1).
pub fn base(chain: &Chain, skill_rewards: &[f32], rho: f64, pending_bonus: f32) -> Base {
    let r1 = skill_rewards
        .get(chain.first() as usize)
        .copied()
        .unwrap_or(0.0);
    let success = r1 as f64 > rho;
    match chain.rest() {
        None => Base::Plain {
            reward: r1,
            terminal: success,
        },
        Some(rest) if success => Base::Handover { rest },
        Some(_) => Base::Pending {
            reward: pending_bonus * r1,
        },
    }
}

/// The relabelled reward of a hand-over row from ψ̄ of the rest of the chain: at (s, ·) for the
/// paper's form (taken at the row's action), at (s', ·) for the next-state form.
pub fn handover_reward(form: RewardForm, rest_q: &[f32], action: usize, gamma: f64) -> f32 {
    match form {
        RewardForm::Paper => rest_q[action.min(rest_q.len() - 1)],
        RewardForm::NextState => (gamma * crate::net::max(rest_q) as f64) as f32,
    }
}

/// Double DQN: y = r + γ(1 − terminal)·ψ̄(s', argmax_a ψ(s', a, c), c). The high level's SMDP
/// target R + γ^k(1 − terminal)·Q̄(s', argmax Q(s', ·)) is this with γ^k for γ.
pub fn double_dqn_target(
    reward: f32,
    terminal: bool,
    gamma: f64,
    q_next_online: &[f32],
    q_next_target: &[f32],
) -> f32 {
    if terminal {
        return reward;
    }
    let a = crate::net::argmax(q_next_online);
    (reward as f64 + gamma * q_next_target[a] as f64) as f32
}

/// Huber loss with δ = 1 (PyTorch's smooth_l1_loss with beta 1) and its derivative.
pub fn huber(x: f32) -> f32 {
    if x.abs() <= 1.0 {
        0.5 * x * x
    } else {
        x.abs() - 0.5
    }
}

pub fn huber_grad(x: f32) -> f32 {
    x.clamp(-1.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_are_classified_by_the_first_skill() {
        let rb = Chain::new(&[0, 1]).unwrap();
        assert_eq!(
            base(&rb, &[0.0, 1.0], 0.0, 0.0),
            Base::Pending { reward: 0.0 },
            "blue's reward does not finish red → blue"
        );
        // The first skill's distance bonus (under ρ) is 0 in the paper's form, kept with pending_bonus.
        let wt = Chain::new(&[0, 3]).unwrap();
        assert_eq!(base(&wt, &[0.025], 0.5, 0.0), Base::Pending { reward: 0.0 });
        assert_eq!(
            base(&wt, &[0.025], 0.5, 1.0),
            Base::Pending { reward: 0.025 }
        );
        assert_eq!(
            base(&wt, &[0.025], 0.5, 0.5),
            Base::Pending { reward: 0.0125 }
        );
        assert_eq!(
            base(&rb, &[1.0, 0.0], 0.0, 1.0),
            Base::Handover {
                rest: Chain::single(1)
            },
            "a success hands over whatever the bonus"
        );
        assert_eq!(
            base(&Chain::single(1), &[1.0, 0.0], 0.0, 0.0),
            Base::Plain {
                reward: 0.0,
                terminal: false
            }
        );
        // Crafting's distance bonus is reward but not success under ρ = 0.5, and a single
        // skill keeps all of it whatever the pending share.
        assert_eq!(
            base(&Chain::single(0), &[0.025], 0.5, 0.0),
            Base::Plain {
                reward: 0.025,
                terminal: false
            }
        );
        // Third order hands over to a second-order chain.
        assert_eq!(
            base(&Chain::new(&[0, 1, 2]).unwrap(), &[1.0], 0.5, 0.0),
            Base::Handover {
                rest: Chain::new(&[1, 2]).unwrap()
            }
        );
    }

    #[test]
    fn targets() {
        let online = [0.0, 3.0, 1.0, 0.0, 0.0, 0.0, 0.0];
        let target = [9.0, 2.0, 5.0, 0.0, 0.0, 0.0, 0.0];
        assert_eq!(
            double_dqn_target(0.5, false, 0.9, &online, &target),
            0.5 + 0.9 * 2.0,
            "target net at the online argmax"
        );
        assert_eq!(double_dqn_target(0.5, true, 0.9, &online, &target), 0.5);
        assert_eq!(handover_reward(RewardForm::Paper, &target, 2, 0.9), 5.0);
        assert!((handover_reward(RewardForm::NextState, &target, 2, 0.9) - 8.1).abs() < 1e-6);
        assert_eq!(
            (huber(0.5), huber(-3.0), huber_grad(-3.0)),
            (0.125, 2.5, -1.0)
        );
    }
}
