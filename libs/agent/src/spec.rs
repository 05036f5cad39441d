//! The network's input: what a UVFA over skill chains sees of an observation.
//!
//! Grid cells are object ids (paper A.5: "each position in the grid is encoded into an object ID
//! and mapped into a learned encoding"); everything else is one-hot or binary: the direction,
//! what the agent carries (Placement) or the 14 flags, the sketch and the task (Crafting), and
//! one one-hot slot per chain position up to the maximum order (a shorter chain repeats its last
//! skill, so order 1 is the chain g → g).

use serde::Deserialize;
use sim::domain::Dense;
use sim::{Domain, EnvConfig, Skill};

use crate::AgentError;

/// Longest chain a network can take (the wire's limit too).
pub use sim::MAX_ORDER;
/// Object ids 0–9 (docs/environments.md, "What the networks observe"); larger ids are clamped, never indexed.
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
    /// An SOS arm's chains on `domain`: each single skill, then each consecutive pair of its
    /// composite tasks' sketches, in order of first appearance (Crafting: 6 and 11).
    pub fn skills_and_sketch_pairs(domain: Domain) -> Vec<Chain> {
        let mut chains: Vec<Chain> = (0..domain.num_skills() as u8).map(Chain::single).collect();
        for task in sim::Task::composite_tasks(domain) {
            for w in task.sketch().windows(2) {
                let pair = Chain::new(&[w[0].0, w[1].0]).expect("two skills make a chain");
                if !chains.contains(&pair) {
                    chains.push(pair);
                }
            }
        }
        chains
    }

    /// The longest beginning of `skills` that is among `trained` (the chains a set of learned
    /// skills knows; empty: any chain), at least its first skill. None for no skills.
    pub fn longest_trained(skills: &[u8], trained: &[Chain]) -> Option<Chain> {
        (1..=skills.len())
            .rev()
            .filter_map(|n| Chain::new(&skills[..n]))
            .find(|c| c.len == 1 || trained.is_empty() || trained.contains(c))
    }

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
            let g = domain.skill(name).ok_or_else(|| {
                format!(
                    "unknown {domain} skill '{name}' in chain '{text}' (known: {})",
                    domain.skill_names().join(", ")
                )
            })?;
            skills.push(g.0);
        }
        Chain::new(&skills)
            .ok_or_else(|| format!("chain '{text}' must have 1 to {MAX_ORDER} skills"))
    }

    pub fn label(&self, domain: Domain) -> String {
        self.skills()
            .iter()
            .map(|&g| domain.skill_names().get(g as usize).copied().unwrap_or("?"))
            .collect::<Vec<_>>()
            .join(">")
    }

    pub fn to_skills(&self) -> Vec<Skill> {
        self.skills().iter().map(|&g| Skill(g)).collect()
    }
}

pub use config::View;

/// Object ids the sector summary counts and the object set encoder reads: 4–9, Crafting's six
/// kinds (Placement's balls and goals).
pub const SECTOR_IDS: std::ops::Range<usize> = 4..NUM_OBJECTS;
/// Kinds of object the object set encoder tells apart.
pub const OBJECT_KINDS: usize = NUM_OBJECTS - 4;
/// Dense inputs of the sector summary: per id and quarter, one-hot "1" or "2 or more".
const SECTOR_INPUTS: usize = (NUM_OBJECTS - 4) * 4 * 2;

/// The shape of the network for one domain and layout size.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Spec {
    /// The domain, whose `Domain::dense` layout the observation's tail follows. (Checkpoints
    /// written before domains were registered say `domain_crafting: true|false`.)
    #[serde(alias = "domain_crafting", deserialize_with = "domain_or_flag")]
    pub domain: Domain,
    /// The network's grid positions: W × H for the grid view, (2M−1)² for the egocentric one.
    pub cells: usize,
    /// The layout, W × H (the first W·H bytes of an observation). 0 in specs written before
    /// views existed, which are grid views (their `cells` is W × H).
    #[serde(default)]
    pub width: usize,
    #[serde(default)]
    pub height: usize,
    #[serde(default)]
    pub view: View,
    /// Whether the network sees the composite task (Crafting's sketch slots and task id; the
    /// paper's A.5 concatenates the sketch). Skills pre-trained on skill tasks only ever see an
    /// empty sketch, so inside a composite task these inputs are new to them: a skill network
    /// may leave them out (their inputs stay, always 0). The high level needs them.
    #[serde(default = "yes")]
    pub task_inputs: bool,
    pub num_skills: usize,
    /// Chain slots of the input (0 for the high-level network, which sees no chain).
    pub max_order: usize,
    pub embed: usize,
    pub hidden: usize,
    /// Outputs: one Q per low-level action (7) for skills, one per chain for the high level.
    #[serde(default = "low_level_actions")]
    pub actions: usize,
    /// Units of the object set encoder (0: none, the paper's network; `net/objects.rs`): each
    /// object of the egocentric view is valued on its own under the row's chain, from its kind,
    /// its place from the agent and the steps to the nearest object of each kind, and the
    /// units' max and mean over the objects add to the first layer.
    #[serde(default)]
    pub objects: usize,
    /// Layers of the object set encoder's per-object MLP: 1 (the units that read the chain are
    /// pooled), or 2 (a second layer of as many units over them, per object and row).
    #[serde(default = "one_layer")]
    pub object_layers: usize,
    /// Whether the first layer reads the paper's per-position encodings of the cells (false:
    /// only the dense inputs and the object set encoder, which must then be on; `embed` and
    /// `l1.cells` stay, untrained).
    #[serde(default = "yes")]
    pub positions: bool,
    /// Whether the object set encoder's units also read the cells around the agent (the 3 × 3
    /// cells of the egocentric window's centre, one-hot): the walls and what lies beside the
    /// agent, which the objects alone do not show. Meant for `positions` false.
    #[serde(default)]
    pub object_local: bool,
    /// The high level's head (`high.head`): each chain's parent action, whose advantage its own
    /// adds to (none: the dueling head of every action alone; [`Spec::with_shared_first`]).
    #[serde(default, skip_serializing_if = "Parents::is_none")]
    pub parents: Parents,
}

/// Per action, the action whose advantage its own adds to: ψ(s, a) = V(s) + u_a − mean(u), with
/// u_a = A_a + A_parent(a) (A_a alone for an action without one). Over chains, a chain's parent
/// is its first skill alone: ψ(s, g1 → g2) = V(s) + A(s, g1) + A(s, g1 → g2), so every chain
/// starting with g1 moves the value they share. The same function class as the plain dueling
/// head (a fixed linear map of the advantages); what it changes is what one update teaches.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct Parents([u8; MAX_HIGH_ACTIONS]);

impl Default for Parents {
    fn default() -> Self {
        Parents([0; MAX_HIGH_ACTIONS])
    }
}

impl Parents {
    /// Action a's parent.
    pub fn of(&self, a: usize) -> Option<usize> {
        self.0
            .get(a)
            .and_then(|&p| p.checked_sub(1))
            .map(usize::from)
    }

    pub fn is_none(&self) -> bool {
        self.0.iter().all(|&p| p == 0)
    }

    /// Each of `chains` longer than one skill takes as parent the chain of its first skill alone,
    /// when the set has it.
    pub fn first_skills(chains: &[Chain]) -> Parents {
        let mut p = Parents::default();
        for (a, c) in chains.iter().enumerate().take(MAX_HIGH_ACTIONS) {
            if c.len > 1 {
                if let Some(s) = chains.iter().position(|x| *x == Chain::single(c.first())) {
                    p.0[a] = s as u8 + 1;
                }
            }
        }
        p
    }
}

impl std::fmt::Debug for Parents {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let n = self.0.iter().rposition(|&p| p != 0).map_or(0, |i| i + 1);
        f.debug_list().entries((0..n).map(|a| self.of(a))).finish()
    }
}

impl serde::Serialize for Parents {
    /// As the list of each action's 1 + parent (0: none), to the last action that has one.
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let n = self.0.iter().rposition(|&p| p != 0).map_or(0, |i| i + 1);
        self.0[..n].serialize(s)
    }
}

impl<'de> serde::Deserialize<'de> for Parents {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let v = Vec::<u8>::deserialize(d)?;
        if v.len() > MAX_HIGH_ACTIONS {
            return Err(serde::de::Error::custom(format!(
                "{} parents: at most {MAX_HIGH_ACTIONS} actions",
                v.len()
            )));
        }
        let mut p = Parents::default();
        p.0[..v.len()].copy_from_slice(&v);
        Ok(p)
    }
}

fn one_layer() -> usize {
    1
}

/// A domain's name, or the flag older checkpoints wrote (true: Crafting, false: Placement).
fn domain_or_flag<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Domain, D::Error> {
    #[derive(serde::Deserialize)]
    #[serde(untagged)]
    enum Written {
        Flag(bool),
        Name(Domain),
    }
    Ok(match Written::deserialize(d)? {
        Written::Flag(true) => Domain::Crafting,
        Written::Flag(false) => Domain::Placement,
        Written::Name(domain) => domain,
    })
}

fn yes() -> bool {
    true
}

fn low_level_actions() -> usize {
    NUM_ACTIONS
}

impl Spec {
    pub fn new(
        config: &EnvConfig,
        max_order: usize,
        embed: usize,
        hidden: usize,
    ) -> Result<Spec, AgentError> {
        if max_order == 0 || max_order > MAX_ORDER {
            return Err(AgentError::Invalid(format!(
                "max_order must be 1..{MAX_ORDER}, got {max_order}"
            )));
        }
        if embed == 0 || hidden == 0 {
            return Err(AgentError::Invalid(
                "embed and hidden must be positive".into(),
            ));
        }
        let (width, height) = config.grid_size();
        Ok(Spec {
            domain: config.domain(),
            cells: width * height,
            width,
            height,
            view: View::Grid,
            task_inputs: true,
            num_skills: config.domain().num_skills(),
            max_order,
            embed,
            hidden,
            actions: NUM_ACTIONS,
            objects: 0,
            object_layers: 1,
            positions: true,
            object_local: false,
            parents: Parents::default(),
        })
    }

    /// This network with an object set encoder of `units` units (0: without one).
    pub fn with_objects(self, units: usize) -> Spec {
        Spec {
            objects: units,
            ..self
        }
    }

    /// This network's object set encoder with `layers` layers per object (1 or 2).
    pub fn with_object_layers(self, layers: usize) -> Spec {
        Spec {
            object_layers: layers,
            ..self
        }
    }

    /// This network's first layer with (true) or without the per-position encodings.
    pub fn with_positions(self, positions: bool) -> Spec {
        Spec { positions, ..self }
    }

    /// This network's object set encoder with (true) or without the cells around the agent.
    pub fn with_object_local(self, local: bool) -> Spec {
        Spec {
            object_local: local,
            ..self
        }
    }

    /// The side of the square of positions the network's cells lie on as rows × columns: the
    /// egocentric window's (2M−1) rows of (2M−1), or the grid's H rows of W.
    pub fn position_grid(&self) -> (usize, usize) {
        match self.view {
            View::Grid => (self.height, self.width),
            View::Egocentric | View::EgocentricSectors => {
                let side = 2 * self.width.max(self.height) - 1;
                (side, side)
            }
        }
    }

    /// This high-level network with the head that adds each chain's advantage to its first
    /// skill's ([`Parents`]).
    pub fn with_shared_first(self, chains: &[Chain]) -> Spec {
        Spec {
            parents: Parents::first_skills(chains),
            ..self
        }
    }

    /// This network seeing the grid through `view`.
    pub fn with_view(self, view: View) -> Spec {
        let cells = match view {
            View::Grid => self.grid_cells(),
            View::Egocentric | View::EgocentricSectors => {
                let side = 2 * self.width.max(self.height) - 1;
                side * side
            }
        };
        Spec {
            cells,
            view,
            ..self
        }
    }

    /// Grid cells of an observation (W × H).
    pub fn grid_cells(&self) -> usize {
        match self.view {
            View::Grid => self.cells,
            View::Egocentric | View::EgocentricSectors => self.width * self.height,
        }
    }

    /// The high-level network over `chains` chains (paper §3, "nth-Order HRL"): the skills'
    /// observation encoding without chain slots, one output per chain.
    pub fn high(
        config: &EnvConfig,
        chains: usize,
        embed: usize,
        hidden: usize,
    ) -> Result<Spec, AgentError> {
        if chains == 0 || chains > MAX_HIGH_ACTIONS {
            return Err(AgentError::Invalid(format!(
                "the high level needs 1..={MAX_HIGH_ACTIONS} chains, got {chains}"
            )));
        }
        let low = Spec::new(config, 1, embed, hidden)?;
        Ok(Spec {
            max_order: 0,
            actions: chains,
            ..low
        })
    }

    pub fn domain(&self) -> Domain {
        self.domain
    }

    /// Dense inputs before the chain slots: the domain's `Domain::dense` layout (direction, then
    /// carrying on Placement; flags, sketch slots and task id on Crafting).
    fn state_extra(&self) -> usize {
        let sectors = if self.view == View::EgocentricSectors {
            SECTOR_INPUTS
        } else {
            0
        };
        sectors + self.domain.dense().iter().map(|d| d.width()).sum::<usize>()
    }

    /// All dense (non-grid) inputs.
    pub fn extra(&self) -> usize {
        self.state_extra() + self.max_order * self.num_skills
    }

    /// The rows of the first layer's host projection table, one per (position, object) pair;
    /// 0 without the per-position encodings (`positions` false), where nothing reads it.
    pub fn projection_rows(&self) -> usize {
        if self.positions {
            self.cells * NUM_OBJECTS
        } else {
            0
        }
    }

    /// The width of the input the flattened-embedding form of the network would see.
    pub fn input_width(&self) -> usize {
        self.cells * self.embed + self.extra()
    }

    /// Bytes of an observation the encoder reads.
    pub fn obs_len(&self) -> usize {
        self.grid_cells() + self.domain.dense().len()
    }

    /// Appends one row: the grid's gather indices (cell p holding object o → p·NUM_OBJECTS + o)
    /// and the dense inputs. Short observations and out-of-range ids are clamped, not trusted.
    pub fn encode(
        &self,
        obs: &[u8],
        chain: &Chain,
        cells_out: &mut Vec<u32>,
        extra_out: &mut Vec<f32>,
    ) {
        let byte = |i: usize| obs.get(i).copied().unwrap_or(0) as usize;
        let n = self.grid_cells();
        let mut counts = [0u8; SECTOR_INPUTS / 2];
        match self.view {
            View::Grid => {
                for p in 0..self.cells {
                    cells_out.push((p * NUM_OBJECTS + byte(p).min(NUM_OBJECTS - 1)) as u32);
                }
            }
            View::Egocentric => self.encode_egocentric(obs, byte(n) & 3, cells_out, None),
            View::EgocentricSectors => {
                self.encode_egocentric(obs, byte(n) & 3, cells_out, Some(&mut counts))
            }
        }
        let start = extra_out.len();
        extra_out.resize(start + self.extra(), 0.0);
        let mut x = &mut extra_out[start..];
        if self.view == View::EgocentricSectors {
            for (i, &c) in counts.iter().enumerate() {
                if c > 0 {
                    x[2 * i + (c as usize).min(2) - 1] = 1.0;
                }
            }
            x = &mut x[SECTOR_INPUTS..];
        }
        let mut at = 0;
        for (i, &d) in self.domain.dense().iter().enumerate() {
            let b = byte(n + i);
            match d {
                Dense::OneHot(k) => x[at + b.min(k - 1)] = 1.0,
                Dense::Task(k) if self.task_inputs => x[at + b.min(k - 1)] = 1.0,
                Dense::Task(_) => {}
                Dense::Flag => x[at] = (b != 0) as u8 as f32,
            }
            at += d.width();
        }
        self.set_chain(&mut x[at..], chain);
    }

    /// Writes `chain` into the chain slots, the last `max_order × num_skills` dense inputs of a
    /// row (`slots`: that part of it, or the whole row's tail), clearing what was there: a row
    /// of one observation serves every chain it is relabelled for.
    pub fn set_chain(&self, slots: &mut [f32], chain: &Chain) {
        let n = self.max_order * self.num_skills;
        let len = slots.len();
        let slots = &mut slots[len - n..];
        slots.fill(0.0);
        for slot in 0..self.max_order {
            let g = (chain.slot(slot) as usize).min(self.num_skills - 1);
            slots[slot * self.num_skills + g] = 1.0;
        }
    }
}

impl Spec {
    /// The egocentric view's gather indices: position (f, r), f ahead and r to the right of the
    /// agent, at index (f + M − 1)·(2M − 1) + (r + M − 1); and, when given, into `counts` (per id of
    /// SECTOR_IDS, then per quarter: ahead, right, behind, left) the objects around the agent.
    fn encode_egocentric(
        &self,
        obs: &[u8],
        dir: usize,
        cells_out: &mut Vec<u32>,
        mut counts: Option<&mut [u8; SECTOR_INPUTS / 2]>,
    ) {
        let (w, h) = (self.width as i64, self.height as i64);
        let grid = &obs[..(self.grid_cells()).min(obs.len())];
        // The agent's cell (drawn over what lies under it); the centre if the bytes have none.
        let at = grid
            .iter()
            .position(|&id| id == sim::OBS_AGENT)
            .unwrap_or((h / 2 * w + w / 2) as usize) as i64;
        let (ax, ay) = (at % w, at / w);
        let (fx, fy) = [(1, 0), (0, 1), (-1, 0), (0, -1)][dir];
        let (rx, ry) = (-fy, fx);
        let m = self.width.max(self.height) as i64;
        for f in -(m - 1)..m {
            for r in -(m - 1)..m {
                let p = ((f + m - 1) * (2 * m - 1) + (r + m - 1)) as usize;
                let (x, y) = (ax + f * fx + r * rx, ay + f * fy + r * ry);
                let o = if (0..w).contains(&x) && (0..h).contains(&y) {
                    grid.get((y * w + x) as usize)
                        .map_or(0, |&b| (b as usize).min(NUM_OBJECTS - 1))
                } else {
                    sim::OBS_WALL as usize
                };
                cells_out.push((p * NUM_OBJECTS + o) as u32);
                if let Some(counts) = counts
                    .as_deref_mut()
                    .filter(|_| SECTOR_IDS.contains(&o) && (f, r) != (0, 0))
                {
                    // Quarters by the larger offset; on a diagonal, ahead or behind.
                    let quarter = if f.abs() >= r.abs() {
                        if f > 0 {
                            0
                        } else {
                            2
                        }
                    } else if r > 0 {
                        1
                    } else {
                        3
                    };
                    let c = &mut counts[(o - SECTOR_IDS.start) * 4 + quarter];
                    *c = c.saturating_add(1);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_spec_names_its_domain_and_older_checkpoints_still_load() {
        let config = EnvConfig::new(sim::Task::parse(Domain::Crafting, "wood").unwrap());
        let spec = Spec::new(&config, 2, 8, 64).unwrap();
        let json = serde_json::to_value(spec).unwrap();
        assert_eq!(json["domain"], "crafting");
        let mut old = json.as_object().unwrap().clone();
        old.remove("domain");
        old.insert("domain_crafting".into(), true.into());
        assert_eq!(
            serde_json::from_value::<Spec>(old.clone().into()).unwrap(),
            spec,
            "domain_crafting: true is Crafting"
        );
        old.insert("domain_crafting".into(), false.into());
        assert_eq!(
            serde_json::from_value::<Spec>(old.into()).unwrap().domain,
            Domain::Placement
        );
        // The dense inputs follow the domain's layout: direction, 14 flags, 4 sketch slots of 7
        // and a task id of 16.
        assert_eq!(spec.extra(), 4 + 14 + 4 * 7 + 16 + 2 * 6);
        assert_eq!(spec.obs_len(), config.obs_len());
    }

    #[test]
    fn chains_normalise_and_parse() {
        let c = Chain::parse(Domain::Placement, "red>blue").unwrap();
        assert_eq!(
            (c.skills(), c.rest().unwrap().skills()),
            (&[0u8, 1][..], &[1u8][..])
        );
        assert_eq!(Chain::new(&[1, 1]).unwrap(), Chain::single(1));
        assert_eq!(Chain::single(1).rest(), None);
        assert_eq!(c.slot(3), 1, "a shorter chain repeats its last skill");
        assert!(Chain::parse(Domain::Placement, "red>green")
            .unwrap_err()
            .contains("green"));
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
        spec.encode(
            &obs,
            &Chain::parse(Domain::Placement, "red>blue").unwrap(),
            &mut cells,
            &mut extra,
        );
        assert_eq!(cells.len(), 32);
        assert_eq!((cells[0], cells[1]), (2, 11));
        assert_eq!(extra, vec![0., 0., 1., 0., 0., 1., 0., 1., 0., 0., 1.]);
        // Garbage never indexes out of range.
        let (mut cells, mut extra) = (Vec::new(), Vec::new());
        spec.encode(&[255u8; 3], &Chain::single(1), &mut cells, &mut extra);
        assert!(cells
            .iter()
            .all(|&i| (i as usize) < spec.cells * NUM_OBJECTS));
    }

    #[test]
    fn egocentric_view_is_the_grid_from_the_agent() {
        use sim::{Domain, Task};
        // Agent at (2,3) facing north; wood at (2,2) (ahead), iron at (3,3) (right), factory at
        // (1,1) (two ahead, one left).
        let text = "crafting task=wood\n######\n#F...#\n#.w..#\n#.^i.#\n#....#\n######\n";
        let env = sim::textmap::parse(text).unwrap();
        let mut obs = vec![0u8; env.obs_len()];
        env.write_obs(&mut obs);
        let config = EnvConfig::new(Task::parse(Domain::Crafting, "wood").unwrap());
        let mut config = config;
        if let EnvConfig::Crafting(c) = &mut config {
            (c.width, c.height) = (6, 6);
        }
        let spec = Spec::new(&config, 1, 4, 8)
            .unwrap()
            .with_view(View::Egocentric);
        assert_eq!(
            (spec.cells, spec.grid_cells(), spec.obs_len()),
            (121, 36, obs.len())
        );
        let (mut cells, mut extra) = (Vec::new(), Vec::new());
        spec.encode(&obs, &Chain::single(0), &mut cells, &mut extra);
        let at = |f: i64, r: i64| cells[((f + 5) * 11 + (r + 5)) as usize] as usize % NUM_OBJECTS;
        assert_eq!(at(0, 0), sim::OBS_AGENT as usize);
        assert_eq!(
            (at(1, 0), at(0, 1), at(2, -1)),
            (4, 6, 9),
            "wood ahead, iron right, factory ahead-left"
        );
        assert_eq!(
            (at(3, 0), at(5, 5), at(-1, 0)),
            (2, 2, 1),
            "the border, beyond the grid, and an empty cell behind"
        );
        assert!(cells
            .iter()
            .enumerate()
            .all(|(p, &i)| i as usize / NUM_OBJECTS == p));
        // The dense inputs are the grid view's.
        let (mut c2, mut e2) = (Vec::new(), Vec::new());
        Spec::new(&config, 1, 4, 8)
            .unwrap()
            .encode(&obs, &Chain::single(0), &mut c2, &mut e2);
        assert_eq!(extra, e2);
        // The sector summary: wood (id 4) ahead, iron (6) to the right, the factory (9) ahead
        // (two ahead, one left), one of each; then the grid view's dense inputs.
        let sectors = Spec::new(&config, 1, 4, 8)
            .unwrap()
            .with_view(View::EgocentricSectors);
        let (mut c3, mut e3) = (Vec::new(), Vec::new());
        sectors.encode(&obs, &Chain::single(0), &mut c3, &mut e3);
        assert_eq!(c3, cells);
        let on: Vec<usize> = (0..SECTOR_INPUTS).filter(|&i| e3[i] == 1.0).collect();
        assert_eq!(on, [0, 2 * (2 * 4 + 1), 2 * (5 * 4)]);
        assert_eq!(&e3[SECTOR_INPUTS..], &e2[..]);
    }

    #[test]
    fn without_the_task_inputs_a_composite_tasks_state_reads_as_a_skill_task_shows_it() {
        // Skill episodes show an empty sketch and task id 0, so a skills' network trained there
        // never learns the weights of the other values. Inside a composite task they would enter
        // its first layer untrained (docs/findings.md). With
        // `task_inputs = false` a composite task's observation encodes as the same state in a
        // skill task, so the skills act as they learned to.
        let axe = EnvConfig::new(sim::Task::parse(Domain::Crafting, "axe").unwrap());
        let mut env = sim::Env::new(&axe, &mut sim::Rng::new(3));
        let mut obs = vec![0u8; axe.obs_len()];
        env.step(3);
        env.write_obs(&mut obs);
        let mut as_skill_task = obs.clone();
        let n = as_skill_task.len();
        assert!(
            obs[n - 5..].iter().all(|&b| b > 0),
            "axe's four sketch slots and its task id are set"
        );
        Domain::Crafting.clear_task_bytes(&mut as_skill_task);
        assert!(
            as_skill_task[n - 5..].iter().all(|&b| b == 0)
                && as_skill_task[..n - 5] == obs[..n - 5],
            "only the task's bytes are cleared"
        );
        let row = |spec: &Spec, o: &[u8]| {
            let (mut cells, mut extra) = (Vec::new(), Vec::new());
            spec.encode(o, &Chain::new(&[0, 4]).unwrap(), &mut cells, &mut extra);
            (cells, extra)
        };
        let reads = Spec::new(&axe, 2, 8, 64)
            .unwrap()
            .with_view(View::EgocentricSectors);
        assert!(reads.task_inputs, "on by default");
        assert_ne!(row(&reads, &obs), row(&reads, &as_skill_task));
        let blind = Spec {
            task_inputs: false,
            ..reads
        };
        assert_eq!(row(&blind, &obs), row(&blind, &as_skill_task));
    }
}
