//! The Placement search graph: every state of a layout (agent cell, direction, both balls),
//! its transitions computed by the real dynamics (`PlacementLayout::step`), built once per
//! layout and shared by every chain.

use std::collections::HashMap;

use super::{Placement, PlacementLayout, PlacementState, CARRIED};
use crate::core::*;
use crate::domain::OracleScratch;
use crate::oracle::solver::{self, ChainValues, Graph};
use crate::rng::Rng;

pub struct PlacementSpace {
    pub layout: PlacementLayout,
    pub graph: Graph,
    index: HashMap<PlacementState, u32>,
}

impl PlacementSpace {
    /// How many states [`PlacementSpace::new`] enumerates for this layout (each free cell for the
    /// agent, times each free cell or the agent's hands for each ball, times 4 directions; an
    /// upper bound, clashes included), before building anything.
    pub fn state_bound(layout: &PlacementLayout) -> u64 {
        let free = layout.walls.iter().filter(|&&w| !w).count() as u64;
        free * (free + 1) * (free + 1) * 4
    }

    pub fn new(layout: &PlacementLayout) -> Self {
        let free: Vec<u16> = (0..layout.walls.len() as u16)
            .filter(|&c| !layout.walls[c as usize])
            .collect();
        let mut ball_places: Vec<u16> = free.clone();
        ball_places.push(CARRIED);
        let mut states = Vec::new();
        for &agent in &free {
            for &red in &ball_places {
                for &blue in &ball_places {
                    let clash = red == agent || blue == agent || red == blue;
                    if clash {
                        continue;
                    }
                    for dir in 0..4 {
                        states.push(PlacementState {
                            agent,
                            dir,
                            balls: [red, blue],
                        });
                    }
                }
            }
        }
        let index: HashMap<PlacementState, u32> = states
            .iter()
            .enumerate()
            .map(|(i, s)| (*s, i as u32))
            .collect();
        let mut graph = Graph::default();
        graph.reset(states.len());
        for (i, s) in states.iter().enumerate() {
            for a in 0..NUM_ACTIONS as u8 {
                let mut t = *s;
                let ev = layout.step(&mut t, a);
                graph.next[i][a as usize] = index[&t];
                graph.events[i][a as usize] = ev;
            }
        }
        graph.finish();
        PlacementSpace {
            layout: layout.clone(),
            graph,
            index,
        }
    }

    pub fn state_index(&self, s: &PlacementState) -> usize {
        self.index[s] as usize
    }
}

/// Placement's oracle cache: the state graph of the newest layout, and its values per chain.
#[derive(Default)]
pub struct PlacementOracle {
    space: Option<PlacementSpace>,
    values: HashMap<Vec<Skill>, ChainValues>,
}

pub fn act(
    cache: &mut PlacementOracle,
    scratch: &mut OracleScratch,
    env: &Placement,
    chain: &[Skill],
    rng: &mut Rng,
) -> Option<u8> {
    if cache.space.as_ref().is_none_or(|p| p.layout != env.layout) {
        cache.space = Some(PlacementSpace::new(&env.layout));
        cache.values.clear();
    }
    let space = cache.space.as_ref().unwrap();
    if !cache.values.contains_key(chain) {
        let mut cv = ChainValues::default();
        scratch.impossible.clear();
        scratch.impossible.resize(chain.len(), false);
        scratch
            .solver
            .solve(&space.graph, chain, &scratch.impossible, &mut cv);
        scratch.plans += 1;
        cache.values.insert(chain.to_vec(), cv);
    }
    solver::best_action(
        &space.graph,
        &cache.values[chain],
        space.state_index(&env.state),
        rng,
    )
}

pub fn steps(cache: &PlacementOracle, env: &Placement, chain: &[Skill]) -> u32 {
    let space = cache.space.as_ref().expect("act planned first");
    cache.values[chain].values[0][space.state_index(&env.state)] as u32
}
