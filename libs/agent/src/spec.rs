//! The network's input: what a UVFA over skill chains sees of an observation.
//!
//! Grid cells are object ids (paper A.5: "each position in the grid is encoded into an object ID
//! and mapped into a learned encoding"); everything else is one-hot or binary: the direction,
//! what the agent carries (Placement) or the 14 flags, the sketch and the task (Crafting), and
//! one one-hot slot per chain position up to the maximum order (a shorter chain repeats its last
//! skill, so order 1 is the chain g → g).

use sim::{Domain, EnvConfig, Skill};

use crate::AgentError;

/// Longest chain a network can take (the wire's limit too).
pub const MAX_ORDER: usize = 4;
/// Object ids 0–9 (ENVIRONMENTS.md "Observation"); larger ids are clamped, never indexed.
pub const NUM_OBJECTS: usize = 10;
pub const NUM_ACTIONS: usize = sim::NUM_ACTIONS;
/// Most chains a high-level network chooses among.
pub const MAX_HIGH_ACTIONS: usize = 64;

/// A skill chain g1 → … → gn, stored without consecutive repeats.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Default)]
pub struct Chain {
    pub skills: [u8; MAX_ORDER],
    pub len: u8,
}

impl Chain {
    /// The chain of these skills with consecutive repeats removed (g → g is g); `None` when
    /// empty or longer than MAX_ORDER after normalising.
    pub fn new(skills: &[u8]) -> Option<Chain> {
        let mut c = Chain::default();
        for &g in skills {
            if c.len > 0 && c.skills[c.len as usize - 1] == g {
                continue;
            }
            if c.len as usize == MAX_ORDER {
                return None;
            }
            c.skills[c.len as usize] = g;
            c.len += 1;
        }
        (c.len > 0).then_some(c)
    }

    pub fn single(g: u8) -> Chain {
        Chain::new(&[g]).unwrap()
    }

    pub fn first(&self) -> u8 {
        self.skills[0]
    }

    pub fn skills(&self) -> &[u8] {
        &self.skills[..self.len as usize]
    }

    /// The order of the chain (1 = first order).
    pub fn order(&self) -> usize {
        self.len as usize
    }

    /// g2 → … → gn, the chain the SOS reward values (None for a first-order chain).
    pub fn rest(&self) -> Option<Chain> {
        (self.len > 1).then(|| Chain::new(&self.skills[1..self.len as usize]).unwrap())
    }

    /// The skill in chain position `slot` (the last one repeats).
    pub fn slot(&self, slot: usize) -> u8 {
        self.skills[slot.min(self.len as usize - 1)]
    }

    /// Parses `red>blue` (skill names of the domain, `>` between positions).
    pub fn parse(domain: Domain, text: &str) -> Result<Chain, String> {
        let mut skills = Vec::new();
        for name in text.split('>') {
            let name = name.trim();
            let g = domain.skill(name).ok_or_else(|| format!("unknown {domain} skill '{name}' in chain '{text}' (known: {})", domain.skill_names().join(", ")))?;
            skills.push(g.0);
        }
        Chain::new(&skills).ok_or_else(|| format!("chain '{text}' must have 1 to {MAX_ORDER} skills"))
    }

    pub fn label(&self, domain: Domain) -> String {
        self.skills().iter().map(|&g| domain.skill_names().get(g as usize).copied().unwrap_or("?")).collect::<Vec<_>>().join(">")
    }

    pub fn to_skills(&self) -> Vec<Skill> {
        self.skills().iter().map(|&g| Skill(g)).collect()
    }
}

/// The shape of the network for one domain and layout size.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Spec {
    pub domain_crafting: bool,
    /// Grid cells (W × H), the first `cells` bytes of an observation.
    pub cells: usize,
    pub num_skills: usize,
    /// Chain slots of the input (0 for the high-level network, which sees no chain).
    pub max_order: usize,
    pub embed: usize,
    pub hidden: usize,
    /// Outputs: one Q per low-level action (7) for skills, one per chain for the high level.
    #[serde(default = "low_level_actions")]
    pub actions: usize,
}

fn low_level_actions() -> usize {
    NUM_ACTIONS
}

impl Spec {
    pub fn new(config: &EnvConfig, max_order: usize, embed: usize, hidden: usize) -> Result<Spec, AgentError> {
        if max_order == 0 || max_order > MAX_ORDER {
            return Err(AgentError::Invalid(format!("max_order must be 1..{MAX_ORDER}, got {max_order}")));
        }
        if embed == 0 || hidden == 0 {
            return Err(AgentError::Invalid("embed and hidden must be positive".into()));
        }
        let (crafting, cells) = match config {
            EnvConfig::Placement(c) => (false, c.width * sim::placement::HEIGHT),
            EnvConfig::Crafting(c) => (true, c.width * c.height),
        };
        Ok(Spec { domain_crafting: crafting, cells, num_skills: config.domain().num_skills(), max_order, embed, hidden, actions: NUM_ACTIONS })
    }

    /// The high-level network over `chains` chains (paper §3, "nth-Order HRL"): the skills'
    /// observation encoding without chain slots, one output per chain.
    pub fn high(config: &EnvConfig, chains: usize, embed: usize, hidden: usize) -> Result<Spec, AgentError> {
        if chains == 0 || chains > MAX_HIGH_ACTIONS {
            return Err(AgentError::Invalid(format!("the high level needs 1..={MAX_HIGH_ACTIONS} chains, got {chains}")));
        }
        let low = Spec::new(config, 1, embed, hidden)?;
        Ok(Spec { max_order: 0, actions: chains, ..low })
    }

    pub fn domain(&self) -> Domain {
        if self.domain_crafting {
            Domain::Crafting
        } else {
            Domain::Placement
        }
    }

    /// Dense inputs before the chain slots: direction, then carrying (Placement) or flags,
    /// sketch slots and task id (Crafting).
    fn state_extra(&self) -> usize {
        if self.domain_crafting {
            4 + sim::crafting::NUM_FLAGS + 4 * (sim::MAX_SKILLS + 1) + 16
        } else {
            4 + 3
        }
    }

    /// All dense (non-grid) inputs.
    pub fn extra(&self) -> usize {
        self.state_extra() + self.max_order * self.num_skills
    }

    /// The width of the input the flattened-embedding form of the network would see.
    pub fn input_width(&self) -> usize {
        self.cells * self.embed + self.extra()
    }

    /// Bytes of an observation the encoder reads.
    pub fn obs_len(&self) -> usize {
        if self.domain_crafting {
            self.cells + 1 + sim::crafting::NUM_FLAGS + 5
        } else {
            self.cells + 2
        }
    }

    /// Appends one row: the grid's gather indices (cell p holding object o → p·NUM_OBJECTS + o)
    /// and the dense inputs. Short observations and out-of-range ids are clamped, not trusted.
    pub fn encode(&self, obs: &[u8], chain: &Chain, cells_out: &mut Vec<u32>, extra_out: &mut Vec<f32>) {
        let byte = |i: usize| obs.get(i).copied().unwrap_or(0) as usize;
        for p in 0..self.cells {
            cells_out.push((p * NUM_OBJECTS + byte(p).min(NUM_OBJECTS - 1)) as u32);
        }
        let start = extra_out.len();
        extra_out.resize(start + self.extra(), 0.0);
        let x = &mut extra_out[start..];
        let n = self.cells;
        x[byte(n).min(3)] = 1.0;
        let mut at = 4;
        if self.domain_crafting {
            for f in 0..sim::crafting::NUM_FLAGS {
                x[at + f] = (byte(n + 1 + f) != 0) as u8 as f32;
            }
            at += sim::crafting::NUM_FLAGS;
            for slot in 0..4 {
                x[at + slot * (sim::MAX_SKILLS + 1) + byte(n + 1 + sim::crafting::NUM_FLAGS + slot).min(sim::MAX_SKILLS)] = 1.0;
            }
            at += 4 * (sim::MAX_SKILLS + 1);
            x[at + byte(n + 5 + sim::crafting::NUM_FLAGS).min(15)] = 1.0;
            at += 16;
        } else {
            x[at + byte(n + 1).min(2)] = 1.0;
            at += 3;
        }
        for slot in 0..self.max_order {
            let g = (chain.slot(slot) as usize).min(self.num_skills - 1);
            x[at + slot * self.num_skills + g] = 1.0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chains_normalise_and_parse() {
        let c = Chain::parse(Domain::Placement, "red>blue").unwrap();
        assert_eq!((c.skills(), c.rest().unwrap().skills()), (&[0u8, 1][..], &[1u8][..]));
        assert_eq!(Chain::new(&[1, 1]).unwrap(), Chain::single(1));
        assert_eq!(Chain::single(1).rest(), None);
        assert_eq!(c.slot(3), 1, "a shorter chain repeats its last skill");
        assert!(Chain::parse(Domain::Placement, "red>green").unwrap_err().contains("green"));
    }

    #[test]
    fn encoding_is_one_hot_per_slot() {
        let config = EnvConfig::new(sim::Task::parse(Domain::Placement, "both").unwrap());
        let spec = Spec::new(&config, 2, 8, 16).unwrap();
        let mut obs = vec![1u8; spec.obs_len()];
        obs[0] = 2;
        obs[spec.cells] = 2; // west
        obs[spec.cells + 1] = 1; // carrying red
        let (mut cells, mut extra) = (Vec::new(), Vec::new());
        spec.encode(&obs, &Chain::parse(Domain::Placement, "red>blue").unwrap(), &mut cells, &mut extra);
        assert_eq!(cells.len(), 32);
        assert_eq!((cells[0], cells[1]), (2, 11));
        assert_eq!(extra, vec![0., 0., 1., 0., 0., 1., 0., 1., 0., 0., 1.]);
        // Garbage never indexes out of range.
        let (mut cells, mut extra) = (Vec::new(), Vec::new());
        spec.encode(&[255u8; 3], &Chain::single(1), &mut cells, &mut extra);
        assert!(cells.iter().all(|&i| (i as usize) < spec.cells * NUM_OBJECTS));
    }
}
