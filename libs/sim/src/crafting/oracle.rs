//! The Crafting search graph: agent cell × direction.
//!
//! Objects never block and a chain's goals are reached by toggling, so the only part of the
//! state a chain's cost depends on is where the agent stands and faces, which objects lie on
//! the grid, and which resources are held. The grid is fixed while a skill runs except for the
//! object its own goal removes, and a resource stage can never complete twice (its flag must
//! become newly true), so a graph over agent states with the plan-time grid is exact: the step
//! that completes a resource stage removes an object that no later stage can use.

use super::{is_resource, object_kind, skill_bit, Crafting, TOOL_BITS};
use crate::core::*;
use crate::domain::OracleScratch;
use crate::oracle::solver::{self, ChainValues, Graph};
use crate::rng::Rng;

/// Rebuilds `graph` for the grid of `env`: state `cell * 4 + dir`, events = the skill whose
/// goal toggling the front object completes.
pub fn build_graph(env: &Crafting, graph: &mut Graph) {
    let n = env.grid.len();
    graph.reset(n * 4);
    for cell in 0..n as u16 {
        let walkable = env.grid[cell as usize] != OBS_WALL;
        for dir in 0..4u8 {
            let s = (cell as usize) * 4 + dir as usize;
            let row = &mut graph.next[s];
            row.fill(s as u32);
            if !walkable {
                continue;
            }
            row[ACTION_LEFT as usize] = (cell as u32) * 4 + turn_left(dir) as u32;
            row[ACTION_RIGHT as usize] = (cell as u32) * 4 + turn_right(dir) as u32;
            let f = env.front_of(cell, dir);
            if env.grid[f as usize] != OBS_WALL {
                row[ACTION_FORWARD as usize] = (f as u32) * 4 + dir as u32;
            }
            if let Some(kind) = object_kind(env.grid[f as usize]) {
                let held = is_resource(kind) && env.flags & skill_bit(kind) != 0;
                if !held {
                    graph.events[s][ACTION_TOGGLE as usize] = 1 << kind;
                }
            }
        }
    }
    graph.finish();
}

/// Stage k of `chain` is impossible when its resource is held before it starts (held at plan
/// time, or collected by an earlier stage).
pub fn impossible_stages(env: &Crafting, chain: &[Skill], out: &mut Vec<bool>) {
    out.clear();
    let mut held = env.flags;
    for g in chain {
        let resource = is_resource(g.0);
        out.push(resource && held & skill_bit(g.0) != 0);
        if resource {
            held |= skill_bit(g.0);
        }
    }
}

#[inline]
pub fn state_index(env: &Crafting) -> usize {
    env.agent as usize * 4 + env.dir as usize
}

/// Crafting's oracle cache: the graph and values of the newest plan, and the (grid, held items
/// without tools) it was made for.
#[derive(Default)]
pub struct CraftingOracle {
    graph: Graph,
    values: ChainValues,
    key: (Vec<u8>, u16),
}

pub fn act(
    cache: &mut CraftingOracle,
    scratch: &mut OracleScratch,
    env: &Crafting,
    chain: &[Skill],
    rng: &mut Rng,
) -> Option<u8> {
    let flags = env.flags & !TOOL_BITS;
    let fresh = cache.values.chain == chain && cache.key.1 == flags && cache.key.0 == env.grid;
    if !fresh {
        build_graph(env, &mut cache.graph);
        impossible_stages(env, chain, &mut scratch.impossible);
        scratch
            .solver
            .solve(&cache.graph, chain, &scratch.impossible, &mut cache.values);
        cache.key.0.clear();
        cache.key.0.extend_from_slice(&env.grid);
        cache.key.1 = flags;
        scratch.plans += 1;
    }
    solver::best_action(&cache.graph, &cache.values, state_index(env), rng)
}

pub fn steps(cache: &CraftingOracle, env: &Crafting, _chain: &[Skill]) -> u32 {
    cache.values.values[0][state_index(env)] as u32
}
