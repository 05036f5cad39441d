//! Exact shortest-path values for a chain of skills on a deterministic transition graph.
//!
//! A chain g1 → … → gn is solved backwards (docs/environments.md, "The exact oracles"): V_{n+1} = 0 and
//! V_k(s) = min_a 1 + (V_{k+1}(s') if the step (s, a) completes g_k, else V_k(s')),
//! the fewest steps that complete g_k and then g_{k+1} … g_n in that order. Each stage is a
//! multi-source breadth-first search: the steps that complete g_k are sources with their own
//! start costs, and unit-cost steps propagate backwards from them.

use crate::core::{Skill, NUM_ACTIONS};
use crate::rng::Rng;

/// Cost of a state from which the chain cannot be completed.
pub const UNREACHABLE: u16 = u16::MAX;

/// Deterministic transitions over `n` states: `next[s][a]` and the skill-success bits of that
/// step `events[s][a]`, with predecessor lists for the backward search.
#[derive(Clone, Debug, Default)]
pub struct Graph {
    pub next: Vec<[u32; NUM_ACTIONS]>,
    pub events: Vec<[u8; NUM_ACTIONS]>,
    pred_start: Vec<u32>,
    pred: Vec<u32>,
}

impl Graph {
    pub fn len(&self) -> usize {
        self.next.len()
    }

    pub fn is_empty(&self) -> bool {
        self.next.is_empty()
    }

    /// Clears the graph to `n` states, keeping allocations (planning runs once per skill).
    pub fn reset(&mut self, n: usize) {
        self.next.clear();
        self.next.resize(n, [0; NUM_ACTIONS]);
        self.events.clear();
        self.events.resize(n, [0; NUM_ACTIONS]);
    }

    /// Builds the predecessor lists once `next` is filled in (counting sort, no per-state Vec).
    pub fn finish(&mut self) {
        let n = self.next.len();
        self.pred_start.clear();
        self.pred_start.resize(n + 1, 0);
        for row in &self.next {
            for &t in row {
                self.pred_start[t as usize + 1] += 1;
            }
        }
        for i in 0..n {
            self.pred_start[i + 1] += self.pred_start[i];
        }
        self.pred.clear();
        self.pred.resize(n * NUM_ACTIONS, 0);
        let mut fill: Vec<u32> = self.pred_start[..n].to_vec();
        for (s, row) in self.next.iter().enumerate() {
            for &t in row {
                self.pred[fill[t as usize] as usize] = s as u32;
                fill[t as usize] += 1;
            }
        }
    }

    fn preds(&self, s: usize) -> &[u32] {
        &self.pred[self.pred_start[s] as usize..self.pred_start[s + 1] as usize]
    }
}

/// Per-stage values of one chain: `values[k][s]` is V_{k+1}(s) (stage k, 0-based, pending).
#[derive(Clone, Debug, Default)]
pub struct ChainValues {
    pub chain: Vec<Skill>,
    pub values: Vec<Vec<u16>>,
}

/// Reusable buffers for solving (no allocation per plan once warmed up).
#[derive(Default)]
pub struct Solver {
    sources: Vec<(u16, u32)>,
    queue: Vec<u32>,
}

impl Solver {
    /// Solves every stage of `chain`; `impossible[k]` marks a stage that can never complete
    /// from here (a resource already held), whose values are all unreachable.
    pub fn solve(
        &mut self,
        graph: &Graph,
        chain: &[Skill],
        impossible: &[bool],
        out: &mut ChainValues,
    ) {
        let n = graph.len();
        out.chain.clear();
        out.chain.extend_from_slice(chain);
        out.values.resize_with(chain.len(), Vec::new);
        for k in (0..chain.len()).rev() {
            let mut v = std::mem::take(&mut out.values[k]);
            v.clear();
            v.resize(n, UNREACHABLE);
            if !impossible[k] {
                let later = out.values.get(k + 1);
                self.solve_stage(graph, chain[k].bit(), later.map(|l| l.as_slice()), &mut v);
            }
            out.values[k] = v;
        }
    }

    fn solve_stage(&mut self, graph: &Graph, bit: u8, later: Option<&[u16]>, v: &mut [u16]) {
        self.sources.clear();
        for (s, (row, ev)) in graph.next.iter().zip(&graph.events).enumerate() {
            let mut best = UNREACHABLE;
            for a in 0..NUM_ACTIONS {
                if ev[a] & bit != 0 {
                    let rest = later.map_or(0, |l| l[row[a] as usize]);
                    if rest != UNREACHABLE {
                        best = best.min(rest + 1);
                    }
                }
            }
            if best != UNREACHABLE {
                self.sources.push((best, s as u32));
            }
        }
        self.sources.sort_unstable();
        // Breadth-first search seeded at different costs: merge the sorted sources with the FIFO
        // queue, whose costs never decrease, so every state is settled at its true cost.
        self.queue.clear();
        let (mut head, mut next_src) = (0, 0);
        loop {
            let from_src = match (self.sources.get(next_src), self.queue.get(head)) {
                (Some(&(c, _)), Some(&q)) => c <= v[q as usize],
                (Some(_), None) => true,
                (None, Some(_)) => false,
                (None, None) => break,
            };
            let s = if from_src {
                let (c, s) = self.sources[next_src];
                next_src += 1;
                if c >= v[s as usize] {
                    continue;
                }
                v[s as usize] = c;
                s
            } else {
                head += 1;
                self.queue[head - 1]
            };
            let c = v[s as usize] + 1;
            for &p in graph.preds(s as usize) {
                let p = p as usize;
                if c < v[p] && stage_edge(graph, p, s, bit) {
                    v[p] = c;
                    self.queue.push(p as u32);
                }
            }
        }
    }
}

/// Whether some step p → s stays in the stage (does not complete the stage's skill).
#[inline]
fn stage_edge(graph: &Graph, p: usize, s: u32, bit: u8) -> bool {
    (0..NUM_ACTIONS).any(|a| graph.next[p][a] == s && graph.events[p][a] & bit == 0)
}

/// The cost of each action from `s` under stage 0 of `cv`, and a uniformly random optimal one
/// (ties broken from `rng`). None when g1 cannot be completed from `s`.
pub fn best_action(graph: &Graph, cv: &ChainValues, s: usize, rng: &mut Rng) -> Option<u8> {
    let bit = cv.chain[0].bit();
    let mut costs = [UNREACHABLE as u32; NUM_ACTIONS];
    for ((cost, &t), &ev) in costs.iter_mut().zip(&graph.next[s]).zip(&graph.events[s]) {
        let rest = if ev & bit != 0 {
            cv.values.get(1).map_or(0, |l| l[t as usize])
        } else {
            cv.values[0][t as usize]
        };
        if rest != UNREACHABLE {
            *cost = rest as u32 + 1;
        }
    }
    let best = *costs.iter().min().unwrap();
    if best == UNREACHABLE as u32 {
        return None;
    }
    let mut ties = [0u8; NUM_ACTIONS];
    let mut n = 0;
    for (a, &c) in costs.iter().enumerate() {
        if c == best {
            ties[n] = a as u8;
            n += 1;
        }
    }
    Some(ties[rng.below(n)])
}
