//! What the high level's actions stand for (the paper's π_HL: a DQN over chains, or over
//! the next skill with the chain taken from the sketch).
//!
//! Over chains, action i runs the i-th chain of a fixed set: an SOS arm on Crafting chooses among
//! 17 chains, most of them near-ties (chains that begin with the same skill differ by a step or
//! two). Over the next skill, action g runs skill g handed the sketch entries that follow it in
//! the episode's task, up to the arm's order: the same 6 choices as a first-order high level,
//! executed by the arm's n-th order skills, so the two arms face the same decision problem and
//! differ only in their skills.

use crate::spec::Chain;
use sim::Skill;

#[derive(Clone, Debug, PartialEq, Eq)]
pub enum HighActions {
    /// Action i runs `chains[i]`. `offer` (other than [`Offer::All`]) leaves out a chain unless
    /// its first skill is offered now and each skill after it would be once the one before it
    /// has succeeded (the position and the items held as that success leaves them): in axe
    /// with nothing held, wood → workbench and iron → wood, not iron → toolshed (the toolshed
    /// waits for the wood and the workbench). `tools` as for [`HighActions::SketchNext`].
    Chains {
        chains: Vec<Chain>,
        offer: Offer,
        tools: u8,
    },
    /// Action g runs skill g followed by the sketch entries after it, `order` skills at most,
    /// cut to its longest beginning among `trained` (the chains the skills learned; empty: any
    /// chain, as the exact oracle runs every one). Learned skills know only their chain set: a
    /// pair the sketch hands on around a skill already done (axe's workbench → toolshed, with
    /// the iron held) was never trained and would wander to the step limit. `offer` says which
    /// skills an episode offers ([`HighActions::outside`]); a skill chosen ahead of the sketch's
    /// order hands over to the entries after its own. `tools`: bit g, skill g uses a tool in
    /// place (`sim::Domain::tools`), which [`Offer::Ready`] holds back.
    SketchNext {
        skills: usize,
        order: usize,
        trained: Vec<Chain>,
        offer: Offer,
        tools: u8,
    },
}

/// Which skills a high level is offered in an episode (`high.offer`); over chains, a chain at a
/// time ([`HighActions::Chains`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Offer {
    /// Every skill.
    #[default]
    All,
    /// The skills the episode's sketch names (bed's never iron or the factory).
    Sketch,
    /// The skills the sketch names at or after the episode's position ([`SketchPos`]), less the
    /// items already held: an entry done is not offered again unless the sketch names its skill
    /// later (shears' workbench). In bed, once the toolshed has made the plank, only grass and
    /// the workbench are offered, and the workbench alone once grass is held. A skill to get an
    /// item held can never succeed (its reward is for the item newly obtained), so chosen it
    /// would run to the step limit: bed's grass, got ahead of the sketch's order, stays an entry
    /// after the position until the toolshed is used.
    Pending,
    /// As `pending`, and a tool only once the sketch entries before it from the position are
    /// done (its ingredients held): used ahead of them, it makes nothing the task needs yet and
    /// its entry stays to be done (bed's workbench before the plank, plank's toolshed before the
    /// wood). Items may still be got in any order, and shears' first workbench skipped (with the
    /// wood and the iron held, one use makes the stick and the shears).
    Ready,
}

impl HighActions {
    /// How many actions the high-level network has.
    pub fn len(&self) -> usize {
        match self {
            HighActions::Chains { chains, .. } => chains.len(),
            HighActions::SketchNext { skills, .. } => *skills,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Bit a: action a is not offered in an episode whose task has `sketch`, with the entries
    /// before `pos` done and the skills of `done` already done (bit g, as the observation carries
    /// it: an item held) ([`Offer`]; over chains, see [`HighActions::Chains`]). None when the
    /// sketch offers nothing (its entries all done).
    pub fn outside(&self, sketch: &[Skill], pos: usize, done: u8) -> u64 {
        let offered = match self {
            HighActions::SketchNext { offer, tools, .. } => {
                match offered_skills(*offer, *tools, sketch, pos, done) {
                    Some(m) => m,
                    None => return 0,
                }
            }
            HighActions::Chains {
                chains,
                offer,
                tools,
            } => chains
                .iter()
                .enumerate()
                .filter(|(_, c)| chain_offered(c, *offer, *tools, sketch, pos, done))
                .fold(0u64, |m, (i, _)| m | bit(i)),
        };
        let all = (0..self.len()).fold(0u64, |m, g| m | bit(g));
        if offered & all == 0 {
            0
        } else {
            all & !offered
        }
    }

    /// The chain action `a` runs in an episode whose task has `sketch`, once the sketch
    /// entries before `pos` are done ([`SketchPos`]) and with the skills of `done` already done
    /// (bit g, as the observation carries it); and, over the next skill, the sketch entry it
    /// stands for (None when g is not in the sketch: it runs alone). Over chains, the entry is
    /// the chain's first skill's, found the same way.
    ///
    /// The entries after g skip done skills, as the sketch follower's chains do: an oracle
    /// skill cannot hand over to an item already held.
    ///
    /// The entry is g's first occurrence at or after `pos`, else its last one before `pos` (a
    /// skill chosen again): shears' sketch wood, workbench, iron, workbench hands workbench →
    /// iron out at its first use and workbench alone at its second.
    pub fn resolve(
        &self,
        a: usize,
        sketch: &[Skill],
        pos: usize,
        done: u8,
    ) -> (Chain, Option<usize>) {
        match self {
            HighActions::Chains { chains, .. } => {
                let c = chains[a.min(chains.len() - 1)];
                (c, entry(sketch, pos, c.first()))
            }
            HighActions::SketchNext {
                skills,
                order,
                trained,
                ..
            } => {
                let g = a.min(skills - 1) as u8;
                match entry(sketch, pos, g) {
                    Some(i) => {
                        let rest = sketch
                            .iter()
                            .enumerate()
                            .skip(i + 1)
                            .filter(|&(j, s)| j != i && done & s.bit() == 0)
                            .map(|(_, s)| s.0);
                        let skills: Vec<u8> = std::iter::once(g)
                            .chain(rest.take((*order).max(1) - 1))
                            .collect();
                        (
                            Chain::longest_trained(&skills, trained).unwrap_or(Chain::single(g)),
                            Some(i),
                        )
                    }
                    None => (Chain::single(g), None),
                }
            }
        }
    }
}

/// One episode's progress through its sketch, as the high level's choices make it: the entry a
/// chain stood for is done when the chain's first skill succeeds. It also keeps which actions
/// changed nothing: a chain that ends with the observation as it began (a tool used again with
/// nothing to make: it "succeeds" at once, in place) is not offered again until the observation
/// changes, so a greedy high level cannot loop on it for the rest of the episode.
///
/// Over the next skill, or over chains with an offer, it also keeps which actions' chains ended
/// unfinished (by the high level's step limit, `high.skill_step_limit`): until a chain next
/// succeeds, such an action runs its skill alone. A learned pair that does not finish its first
/// skill repeats itself when chosen again (greedy skills in a deterministic world), while the
/// single skill, trained on the same states without the look-ahead, is the one that reliably
/// finishes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SketchPos {
    pos: usize,
    running: Option<usize>,
    action: usize,
    blocked: u64,
    alone: u64,
}

impl SketchPos {
    pub fn pos(&self) -> usize {
        self.pos
    }

    /// A new episode.
    pub fn restart(&mut self) {
        *self = SketchPos::default();
    }

    /// The chain for action `a` ([`HighActions::resolve`]), remembered as running until
    /// [`SketchPos::ended`]. It stands for its sketch entry only when every entry before it from
    /// the current position is done (an item held): a tool used ahead of its ingredients
    /// "succeeds" as a skill but makes nothing, and must not move the position past them.
    pub fn start(&mut self, actions: &HighActions, a: usize, sketch: &[Skill], done: u8) -> Chain {
        let (chain, entry) = actions.resolve(a, sketch, self.pos, done);
        self.running = entry.filter(|&i| stands_for(sketch, self.pos, i, done));
        self.action = a;
        let offered = match actions {
            HighActions::SketchNext { .. } => true,
            HighActions::Chains { offer, .. } => *offer != Offer::All,
        };
        let alone = offered && self.alone & bit(a) != 0;
        if alone {
            Chain::single(chain.first())
        } else {
            chain
        }
    }

    /// The running chain ended; `succeeded` when by its first skill's success, `unchanged` when
    /// the observation is the one it started from. Not succeeded: by the step limit (or the
    /// episode's end, after which [`SketchPos::restart`] clears everything).
    pub fn ended(&mut self, succeeded: bool, unchanged: bool) {
        if succeeded {
            self.alone = 0;
        } else {
            self.alone |= bit(self.action);
        }
        if let (true, Some(i)) = (succeeded, self.running.take()) {
            self.pos = self.pos.max(i + 1);
        }
        if unchanged {
            self.blocked |= bit(self.action);
        } else {
            self.blocked = 0;
        }
    }

    /// Bit a: action a changed nothing since the observation last changed (not to be chosen).
    pub fn blocked(&self) -> u64 {
        self.blocked
    }

    /// The actions not to be chosen now in an episode whose task has `sketch`, with the skills of
    /// `done` already done: [`SketchPos::blocked`] and [`HighActions::outside`].
    pub fn mask(&self, actions: &HighActions, sketch: &[Skill], done: u8) -> u64 {
        self.blocked | actions.outside(sketch, self.pos, done)
    }
}

/// Whether every one of `entries` is done (bit g of `done`: an item held).
fn all_done(entries: &[Skill], done: u8) -> bool {
    entries.iter().all(|s| done & s.bit() != 0)
}

/// The sketch entry skill g stands for with the entries before `pos` done: its first
/// occurrence at or after `pos`, else its last one before `pos` (a skill chosen again).
fn entry(sketch: &[Skill], pos: usize, g: u8) -> Option<usize> {
    sketch
        .iter()
        .enumerate()
        .skip(pos)
        .find(|(_, s)| s.0 == g)
        .map(|(i, _)| i)
        .or_else(|| {
            sketch[..pos.min(sketch.len())]
                .iter()
                .rposition(|s| s.0 == g)
        })
}

/// Whether a skill's success at entry `i` moves the position past it: every entry before it
/// from `pos` is done (a tool used ahead of its ingredients makes nothing), or it lies behind.
fn stands_for(sketch: &[Skill], pos: usize, i: usize, done: u8) -> bool {
    let pos = pos.min(sketch.len());
    i < pos || all_done(&sketch[pos..i], done)
}

/// Bit g: the skills `offer` offers with the entries before `pos` done and the items of `done`
/// held ([`Offer`]); None for [`Offer::All`] (nothing left out).
fn offered_skills(offer: Offer, tools: u8, sketch: &[Skill], pos: usize, done: u8) -> Option<u64> {
    fn named<'a>(entries: impl Iterator<Item = &'a Skill>) -> u64 {
        entries.fold(0u64, |m, s| m | bit(s.0 as usize))
    }
    match offer {
        Offer::All => None,
        Offer::Sketch => Some(named(sketch.iter())),
        Offer::Pending | Offer::Ready => {
            let rest = &sketch[pos.min(sketch.len())..];
            // `ready` holds a tool back while an entry before it is still to be done.
            let held_back = |k: usize, s: &Skill| {
                offer == Offer::Ready && tools & s.bit() != 0 && !all_done(&rest[..k], done)
            };
            Some(named(
                rest.iter()
                    .enumerate()
                    .filter(|&(k, s)| done & s.bit() == 0 && !held_back(k, s))
                    .map(|(_, s)| s),
            ))
        }
    }
}

/// Whether `offer` offers chain `c` ([`HighActions::Chains`]): its first skill now, and each
/// later one once the skill before it has succeeded. A success moves the position as
/// [`SketchPos::ended`] does, and an item (a skill not among `tools`) is then held.
fn chain_offered(
    c: &Chain,
    offer: Offer,
    tools: u8,
    sketch: &[Skill],
    mut pos: usize,
    mut done: u8,
) -> bool {
    for &g in c.skills() {
        let Some(offered) = offered_skills(offer, tools, sketch, pos, done) else {
            return true;
        };
        if offered & bit(g as usize) == 0 {
            return false;
        }
        if let Some(i) = entry(sketch, pos, g).filter(|&i| stands_for(sketch, pos, i, done)) {
            pos = pos.max(i + 1);
        }
        if tools & Skill(g).bit() == 0 {
            done |= Skill(g).bit();
        }
    }
    true
}

fn bit(a: usize) -> u64 {
    1u64.checked_shl(a as u32).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sk(ids: &[u8]) -> Vec<Skill> {
        ids.iter().map(|&g| Skill(g)).collect()
    }

    #[test]
    fn over_chains_an_action_is_its_chain() {
        let chains = vec![Chain::single(2), Chain::new(&[0, 3]).unwrap()];
        let a = HighActions::Chains {
            chains: chains.clone(),
            offer: Offer::All,
            tools: 0,
        };
        assert_eq!(a.len(), 2);
        assert_eq!(
            a.resolve(1, &sk(&[5]), 0, 0),
            (chains[1], None),
            "skill 0 is not in the sketch"
        );
        assert_eq!(
            a.resolve(0, &sk(&[1, 2]), 0, 0),
            (chains[0], Some(1)),
            "the entry of its first skill"
        );
    }

    /// Shears (wood, workbench, iron, workbench) at order 2: workbench → iron at its first use,
    /// workbench alone at its second; a skill outside the sketch runs alone; order 1 is the
    /// skill itself; order 3 takes up to three entries.
    #[test]
    fn over_the_next_skill_the_sketch_supplies_the_rest_of_the_chain() {
        let shears = sk(&[0, 4, 2, 4]);
        let two = HighActions::SketchNext {
            skills: 6,
            order: 2,
            trained: Vec::new(),
            offer: Offer::All,
            tools: 0,
        };
        assert_eq!(two.len(), 6);
        assert_eq!(
            two.resolve(0, &shears, 0, 0),
            (Chain::new(&[0, 4]).unwrap(), Some(0))
        );
        assert_eq!(
            two.resolve(4, &shears, 0, 0),
            (Chain::new(&[4, 2]).unwrap(), Some(1))
        );
        assert_eq!(two.resolve(4, &shears, 2, 0), (Chain::single(4), Some(3)));
        assert_eq!(
            two.resolve(0, &shears, 2, 0),
            (Chain::new(&[0, 4]).unwrap(), Some(0)),
            "wood again: its last use before pos"
        );
        assert_eq!(
            two.resolve(1, &shears, 0, 0),
            (Chain::single(1), None),
            "grass is not in shears' sketch"
        );
        let one = HighActions::SketchNext {
            skills: 6,
            order: 1,
            trained: Vec::new(),
            offer: Offer::All,
            tools: 0,
        };
        assert_eq!(one.resolve(4, &shears, 0, 0), (Chain::single(4), Some(1)));
        let three = HighActions::SketchNext {
            skills: 6,
            order: 3,
            trained: Vec::new(),
            offer: Offer::All,
            tools: 0,
        };
        assert_eq!(
            three.resolve(0, &shears, 0, 0),
            (Chain::new(&[0, 4, 2]).unwrap(), Some(0))
        );
        assert_eq!(
            three.resolve(2, &shears, 0, 0),
            (Chain::new(&[2, 4]).unwrap(), Some(2))
        );
        // Bed (wood, toolshed, grass, workbench) with grass already held: toolshed hands over
        // to workbench, as the sketch follower would.
        let bed = sk(&[0, 3, 1, 4]);
        assert_eq!(
            two.resolve(3, &bed, 1, Skill(1).bit()),
            (Chain::new(&[3, 4]).unwrap(), Some(1))
        );
        assert_eq!(
            two.resolve(3, &bed, 1, 0),
            (Chain::new(&[3, 1]).unwrap(), Some(1))
        );
        // Learned skills run only the chains they trained: axe (wood, workbench, iron,
        // toolshed) with the iron held hands workbench → toolshed, which the sketches' pairs do
        // not hold, so the workbench runs alone.
        let axe = sk(&[0, 4, 2, 3]);
        let pairs = [
            Chain::new(&[0, 4]).unwrap(),
            Chain::new(&[4, 2]).unwrap(),
            Chain::new(&[2, 3]).unwrap(),
        ];
        let learned = HighActions::SketchNext {
            skills: 6,
            order: 2,
            trained: (0..6).map(Chain::single).chain(pairs).collect(),
            offer: Offer::All,
            tools: 0,
        };
        assert_eq!(
            two.resolve(4, &axe, 1, Skill(2).bit()),
            (Chain::new(&[4, 3]).unwrap(), Some(1)),
            "the oracle runs any chain"
        );
        assert_eq!(
            learned.resolve(4, &axe, 1, Skill(2).bit()),
            (Chain::single(4), Some(1))
        );
        assert_eq!(
            learned.resolve(4, &axe, 1, 0),
            (Chain::new(&[4, 2]).unwrap(), Some(1))
        );
    }

    #[test]
    fn progress_moves_past_an_entry_only_when_its_chain_succeeds() {
        let shears = sk(&[0, 4, 2, 4]);
        let a = HighActions::SketchNext {
            skills: 6,
            order: 2,
            trained: Vec::new(),
            offer: Offer::All,
            tools: 0,
        };
        let mut p = SketchPos::default();
        assert_eq!(p.start(&a, 4, &shears, 0), Chain::new(&[4, 2]).unwrap());
        p.ended(false, false);
        assert_eq!(
            p.pos(),
            0,
            "a workbench that failed (no wood yet) moves nothing"
        );
        p.start(&a, 0, &shears, 0);
        p.ended(true, false);
        p.start(&a, 4, &shears, 0);
        p.ended(true, false);
        p.start(&a, 2, &shears, 0);
        p.ended(true, false);
        assert_eq!((p.pos(), p.start(&a, 4, &shears, 0)), (3, Chain::single(4)));
        p.start(&a, 1, &shears, 0);
        p.ended(true, false);
        assert_eq!(p.pos(), 3, "a skill outside the sketch moves nothing");
        p.restart();
        assert_eq!(p.pos(), 0);
        // Bed (wood, toolshed, grass, workbench): the toolshed used before any wood succeeds as a
        // skill and moves nothing; with the wood held it stands for its entry.
        let bed = sk(&[0, 3, 1, 4]);
        p.start(&a, 3, &bed, 0);
        p.ended(true, false);
        assert_eq!(p.pos(), 0, "a tool ahead of its ingredients");
        p.start(&a, 3, &bed, Skill(0).bit());
        p.ended(true, false);
        assert_eq!(p.pos(), 2, "the wood was held: wood and toolshed are done");
        // A workbench used again in place changes nothing: blocked until something changes.
        p.start(&a, 4, &bed, 0);
        p.ended(true, true);
        assert_eq!(p.blocked(), 1 << 4);
        p.start(&a, 3, &bed, 0);
        p.ended(true, true);
        assert_eq!(p.blocked(), 1 << 4 | 1 << 3);
        p.start(&a, 1, &bed, 0);
        p.ended(true, false);
        assert_eq!(p.blocked(), 0, "the grass changed the observation");
        p.restart();
        assert_eq!(p.blocked(), 0);
    }

    /// Bed (wood, toolshed, grass, workbench) at order 2: a wood → toolshed pair cut off by the
    /// step limit runs as wood alone when chosen again, until a chain succeeds; over chains an
    /// action stays its chain, unless an offer applies (the high level over the sketch).
    #[test]
    fn a_pair_cut_off_unfinished_runs_its_skill_alone_until_a_chain_succeeds() {
        let bed = sk(&[0, 3, 1, 4]);
        let a = HighActions::SketchNext {
            skills: 6,
            order: 2,
            trained: Vec::new(),
            offer: Offer::All,
            tools: 0,
        };
        let mut p = SketchPos::default();
        let pair = Chain::new(&[0, 3]).unwrap();
        assert_eq!(p.start(&a, 0, &bed, 0), pair);
        p.ended(false, false);
        assert_eq!(
            p.start(&a, 0, &bed, 0),
            Chain::single(0),
            "cut off: wood alone"
        );
        p.ended(false, false);
        assert_eq!(
            p.start(&a, 1, &bed, 0),
            Chain::new(&[1, 4]).unwrap(),
            "another action keeps its pair"
        );
        p.ended(true, false);
        assert_eq!(
            p.start(&a, 0, &bed, 0),
            pair,
            "a chain succeeded: pairs again"
        );
        p.ended(false, false);
        p.restart();
        assert_eq!(p.start(&a, 0, &bed, 0), pair, "a new episode");
        let chains = HighActions::Chains {
            chains: vec![pair],
            offer: Offer::All,
            tools: 0,
        };
        let mut q = SketchPos::default();
        q.start(&chains, 0, &bed, 0);
        q.ended(false, false);
        assert_eq!(
            q.start(&chains, 0, &bed, 0),
            pair,
            "over chains an action is its chain"
        );
        let offered = HighActions::Chains {
            chains: vec![pair],
            offer: Offer::Ready,
            tools: sim::Domain::Crafting.tools(),
        };
        let mut r = SketchPos::default();
        r.start(&offered, 0, &bed, 0);
        r.ended(false, false);
        assert_eq!(
            r.start(&offered, 0, &bed, 0),
            Chain::single(0),
            "over chains with an offer: cut off, wood alone"
        );
    }

    /// Bed (wood, toolshed, grass, workbench): `sketch` offers neither iron nor the factory;
    /// `pending` drops the toolshed too once its entry is done, but keeps shears' workbench
    /// (named again later), and drops the items held; `all`, or chains under `all`, leave
    /// nothing out.
    #[test]
    fn the_offer_leaves_out_what_the_sketch_does_not_name_or_has_done() {
        let bed = sk(&[0, 3, 1, 4]);
        let shears = sk(&[0, 4, 2, 4]);
        let next = |offer| HighActions::SketchNext {
            skills: 6,
            order: 2,
            trained: Vec::new(),
            offer,
            tools: 0,
        };
        let sketch = next(Offer::Sketch);
        assert_eq!(sketch.outside(&bed, 0, 0), 1 << 2 | 1 << 5);
        assert_eq!(
            sketch.outside(&bed, 2, 0),
            1 << 2 | 1 << 5,
            "the whole sketch, done or not"
        );
        assert_eq!(sketch.outside(&shears, 0, 0), 1 << 1 | 1 << 3 | 1 << 5);
        let pending = next(Offer::Pending);
        assert_eq!(pending.outside(&bed, 0, 0), 1 << 2 | 1 << 5);
        assert_eq!(
            pending.outside(&bed, 2, 0),
            1 << 0 | 1 << 2 | 1 << 3 | 1 << 5,
            "grass and the workbench left"
        );
        assert_eq!(
            pending.outside(&shears, 2, 0),
            1 << 0 | 1 << 1 | 1 << 3 | 1 << 5,
            "iron and the workbench again"
        );
        assert_eq!(
            pending.outside(&bed, 4, 0),
            0,
            "nothing left to offer: nothing left out"
        );
        let mut p = SketchPos::default();
        p.start(&pending, 0, &bed, 0);
        p.ended(true, false);
        p.start(&pending, 3, &bed, Skill(0).bit());
        p.ended(true, false);
        assert_eq!(p.pos(), 2);
        p.start(&pending, 4, &bed, 0);
        p.ended(true, true);
        assert_eq!(
            p.mask(&pending, &bed, 0),
            1 << 0 | 1 << 2 | 1 << 3 | 1 << 5 | 1 << 4,
            "and what changed nothing"
        );
        // An item held is not offered, even at an entry after the position: in bed, the grass
        // got ahead of the toolshed leaves the toolshed and the workbench; in shears, with the
        // wood done (the position past it) and the iron held, the workbench alone.
        let (wood, grass, iron) = (Skill(0).bit(), Skill(1).bit(), Skill(2).bit());
        assert_eq!(pending.outside(&bed, 0, grass), 1 << 1 | 1 << 2 | 1 << 5);
        assert_eq!(
            pending.outside(&bed, 1, wood | grass),
            1 << 0 | 1 << 1 | 1 << 2 | 1 << 5,
            "the toolshed and the workbench"
        );
        assert_eq!(
            pending.outside(&shears, 1, wood | iron),
            1 << 0 | 1 << 1 | 1 << 2 | 1 << 3 | 1 << 5,
            "the workbench alone"
        );
        assert_eq!(
            sketch.outside(&bed, 1, wood | grass),
            1 << 2 | 1 << 5,
            "the sketch offer keeps what it names"
        );
        assert_eq!(
            pending.outside(&sk(&[2, 0]), 0, wood | iron),
            0,
            "a sketch of held items only: nothing left out"
        );
        assert_eq!(next(Offer::All).outside(&bed, 2, wood | grass), 0);
        assert_eq!(
            HighActions::Chains {
                chains: vec![Chain::single(2)],
                offer: Offer::All,
                tools: 0
            }
            .outside(&bed, 0, 0),
            0
        );
    }

    /// `ready`: as `pending`, and a tool only once the entries before it from the position are
    /// done. Plank's toolshed waits for the wood; bed's workbench for the toolshed's entry and
    /// the grass, while the grass may come first; shears' first workbench is offered once the
    /// wood is held, with the iron or without it.
    #[test]
    fn the_ready_offer_holds_a_tool_back_until_the_entries_before_it_are_done() {
        let tools = sim::Domain::Crafting.tools();
        assert_eq!(tools, Skill(3).bit() | Skill(4).bit() | Skill(5).bit());
        let ready = HighActions::SketchNext {
            skills: 6,
            order: 2,
            trained: Vec::new(),
            offer: Offer::Ready,
            tools,
        };
        let (wood, grass, iron) = (Skill(0).bit(), Skill(1).bit(), Skill(2).bit());
        let only = |skills: &[u8]| 0b11_1111 & !skills.iter().fold(0u64, |m, &g| m | 1 << g);
        let (plank, bed, shears) = (sk(&[0, 3]), sk(&[0, 3, 1, 4]), sk(&[0, 4, 2, 4]));
        assert_eq!(
            ready.outside(&plank, 0, 0),
            only(&[0]),
            "the wood, not the toolshed"
        );
        assert_eq!(ready.outside(&plank, 0, wood), only(&[3]));
        assert_eq!(
            ready.outside(&bed, 0, 0),
            only(&[0, 1]),
            "the wood and the grass"
        );
        assert_eq!(ready.outside(&bed, 0, wood), only(&[1, 3]));
        assert_eq!(
            ready.outside(&bed, 0, wood | grass),
            only(&[3]),
            "not the workbench before the plank"
        );
        assert_eq!(ready.outside(&bed, 2, wood | grass), only(&[4]));
        assert_eq!(ready.outside(&shears, 0, 0), only(&[0, 2]));
        assert_eq!(
            ready.outside(&shears, 1, wood),
            only(&[2, 4]),
            "the first workbench, or the iron first"
        );
        assert_eq!(
            ready.outside(&shears, 1, wood | iron),
            only(&[4]),
            "one use then makes the stick and the shears"
        );
        assert_eq!(ready.outside(&shears, 3, wood | iron), only(&[4]));
        let pending = HighActions::SketchNext {
            skills: 6,
            order: 2,
            trained: Vec::new(),
            offer: Offer::Pending,
            tools,
        };
        assert_eq!(
            pending.outside(&bed, 0, wood | grass),
            only(&[3, 4]),
            "pending offers the tools ahead of their entries"
        );
    }

    /// Over chains (an SOS arm's 6 skills and the sketches' 11 pairs), `ready` offers a chain
    /// when its first skill is offered and its second would be once the first has succeeded:
    /// axe with nothing held offers iron → wood (bridge's pair), not iron → toolshed; shears
    /// with the wood held offers iron → workbench, the pair for skipping the first workbench.
    #[test]
    fn over_chains_the_offer_follows_each_skill_of_the_chain() {
        let chains = Chain::skills_and_sketch_pairs(sim::Domain::Crafting);
        assert_eq!(chains.len(), 17, "the 6 skills and the sketches' 11 pairs");
        let ready = HighActions::Chains {
            chains: chains.clone(),
            offer: Offer::Ready,
            tools: sim::Domain::Crafting.tools(),
        };
        let offered = |sketch: &[Skill], pos, done| {
            let out = ready.outside(sketch, pos, done);
            let mut v: Vec<Vec<u8>> = (0..chains.len())
                .filter(|&i| out & 1 << i == 0)
                .map(|i| chains[i].skills().to_vec())
                .collect();
            v.sort();
            v
        };
        let (axe, shears, bed) = (sk(&[0, 4, 2, 3]), sk(&[0, 4, 2, 4]), sk(&[0, 3, 1, 4]));
        let (wood, iron) = (Skill(0).bit(), Skill(2).bit());
        assert_eq!(
            offered(&axe, 0, 0),
            vec![vec![0], vec![0, 4], vec![2], vec![2, 0]]
        );
        assert_eq!(
            offered(&shears, 1, wood),
            vec![vec![2], vec![2, 4], vec![4], vec![4, 2]]
        );
        assert_eq!(
            offered(&shears, 1, wood | iron),
            vec![vec![4]],
            "workbench → iron: the iron is held"
        );
        assert_eq!(
            offered(&bed, 0, 0),
            vec![vec![0], vec![0, 3], vec![1]],
            "grass → toolshed: the toolshed waits for the wood"
        );
        assert_eq!(offered(&bed, 2, wood), vec![vec![1], vec![1, 4]]);
        // The position moves with the chain's first skill, as the sketch's own entry.
        let mut p = SketchPos::default();
        let wood_workbench = chains.iter().position(|c| c.skills() == [0, 4]).unwrap();
        assert_eq!(
            p.start(&ready, wood_workbench, &axe, 0),
            chains[wood_workbench]
        );
        p.ended(true, false);
        assert_eq!(p.pos(), 1);
        let all = HighActions::Chains {
            chains,
            offer: Offer::All,
            tools: 0,
        };
        assert_eq!(all.outside(&axe, 0, 0), 0, "all: nothing left out");
    }
}
