//! What the high level's actions stand for (the paper's π_HL over chains, §3 "nth-Order HRL").
//!
//! Action i runs the i-th chain of a fixed set: a first-order arm on Crafting chooses among its
//! 6 skills, an SOS arm among the 6 skills and the sketches' 11 pairs. Every action is open at
//! every choice, as in the paper: nothing masks or guards the high level, which learns from the
//! task reward alone.

use crate::spec::Chain;

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct HighActions {
    /// Action i runs `chains[i]`.
    pub chains: Vec<Chain>,
}

impl HighActions {
    pub fn new(chains: Vec<Chain>) -> HighActions {
        HighActions { chains }
    }

    /// How many actions the high-level network has.
    pub fn len(&self) -> usize {
        self.chains.len()
    }

    pub fn is_empty(&self) -> bool {
        self.chains.is_empty()
    }

    /// The chain action `a` runs (the last one for an action past the end).
    pub fn chain(&self, a: usize) -> Chain {
        self.chains[a.min(self.chains.len() - 1)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_action_is_its_chain() {
        let chains = vec![Chain::single(2), Chain::new(&[0, 3]).unwrap()];
        let a = HighActions::new(chains.clone());
        assert_eq!(a.len(), 2);
        assert_eq!(a.chain(0), chains[0]);
        assert_eq!(a.chain(1), chains[1]);
        assert_eq!(a.chain(7), chains[1], "past the end: the last chain");
    }
}
