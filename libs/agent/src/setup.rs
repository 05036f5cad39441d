//! What a run config asks of the learning side: the networks' shapes, the high level's actions,
//! the learner's settings and the replay tables' size, read off a [`config::RunConfig`]. Here
//! rather than in `config`, so that the config (and the nodes that only read it) do not depend
//! on the network.

use config::{HighHead, Relabel, RunConfig};

/// [`RunConfig`]'s learning side (`use agent::RunSetup`).
pub trait RunSetup {
    /// The skills' network (`[learner]`).
    fn skills_spec(&self) -> Result<crate::Spec, String>;

    /// The high-level network (`[high]`) over its actions.
    fn high_spec(&self) -> Result<crate::Spec, String>;

    /// The high level's actions: one per chain of the planner's set (`planner.chains`, or the
    /// arm's own).
    fn high_actions(&self) -> Result<crate::HighActions, String>;

    /// The replay tables a node set of this config allocates: the key that sizes each, its
    /// capacity and the bytes it takes.
    fn replay_tables(&self) -> Vec<(&'static str, usize, u64)>;

    /// The learner's settings for the skills' network, or with `high` for the high level's
    /// (SMDP targets, no relabelling): what the learner node and `sos train-high` train with.
    fn learner_config(&self, high: bool) -> crate::LearnerConfig;
}

impl RunSetup for RunConfig {
    fn skills_spec(&self) -> Result<crate::Spec, String> {
        let env = self.env.env_config()?;
        let l = &self.learner;
        let spec = encoded(
            crate::Spec::new(&env, l.max_order, l.embed, l.hidden).map_err(|e| e.to_string())?,
            l.view,
            [l.objects, l.object_layers],
            [l.positions, l.object_local],
        );
        Ok(crate::Spec {
            task_inputs: l.task_inputs,
            ..spec
        })
    }

    fn high_spec(&self) -> Result<crate::Spec, String> {
        let env = self.env.env_config()?;
        let actions = self.high_actions()?;
        let h = &self.high;
        let spec = encoded(
            crate::Spec::high(&env, actions.len(), h.embed, h.hidden).map_err(|e| e.to_string())?,
            h.view,
            [h.objects, h.object_layers],
            [h.positions, h.object_local],
        );
        Ok(match h.head {
            HighHead::Dueling => spec,
            HighHead::SharedFirst => spec.with_shared_first(&actions.chains),
        })
    }

    fn high_actions(&self) -> Result<crate::HighActions, String> {
        let chains = self.chain_set(&self.planner.chains)?;
        Ok(crate::HighActions::new(
            chains
                .iter()
                .map(|c| {
                    crate::Chain::new(c).ok_or_else(|| format!("chain {c:?} is empty or too long"))
                })
                .collect::<Result<_, _>>()?,
        ))
    }

    fn replay_tables(&self) -> Vec<(&'static str, usize, u64)> {
        let table = |key, capacity| {
            (
                key,
                capacity,
                crate::replay::table_bytes::<messages::Transition>(capacity),
            )
        };
        let mut tables = Vec::new();
        if self.learner.enabled {
            tables.push(table("replay.capacity", self.replay.capacity));
        }
        if self.high.enabled {
            tables.push(table("high.capacity", self.high.capacity));
        }
        tables
    }

    fn learner_config(&self, high: bool) -> crate::LearnerConfig {
        let l = &self.learner;
        let d = self.dqn(high);
        let mut c = crate::LearnerConfig {
            gamma: d.gamma,
            rho: self.executor.rho,
            grad_clip: d.grad_clip,
            target_update: (d.target_update / d.replay_frequency).max(1),
            form: l.reward_form,
            smdp: high,
            ..Default::default()
        };
        if l.relabel.draws() && !high {
            c.relabel_sample = l.relabel_sample;
            c.relabel_singles = l.relabel == Relabel::Singles;
            c.relabel_handovers = l.relabel_handovers;
        }
        c.pending_bonus = l.pending_bonus && !high;
        c.adam.lr = d.lr;
        c
    }
}

/// `spec` with a section's view and object set encoder settings (`[objects, object_layers]`,
/// `[positions, object_local]`), which `[learner]` and `[high]` both have.
fn encoded(
    spec: crate::Spec,
    view: crate::View,
    [objects, layers]: [usize; 2],
    [positions, local]: [bool; 2],
) -> crate::Spec {
    spec.with_view(view)
        .with_objects(objects)
        .with_object_layers(layers)
        .with_positions(positions)
        .with_object_local(local)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The object set encoder's keys reach the skills' network.
    #[test]
    fn the_skills_network_takes_the_learners_encoder_settings() {
        let c = RunConfig::parse("[learner]\nview = \"egocentric_sectors\"\nobjects = 64\nobject_layers = 2\npositions = false\nobject_local = true\n", "x", &[]).unwrap();
        let s = c.skills_spec().unwrap();
        assert_eq!(
            (s.objects, s.object_layers, s.positions, s.object_local),
            (64, 2, false, true)
        );
    }

    /// The high level has one action per chain of the planner's set.
    #[test]
    fn the_high_level_has_one_action_per_chain() {
        let text = "[env]\ndomain = \"crafting\"\ntask = \"composites\"\n[planner]\nkind = \"dqn\"\nchains = [\"wood\", \"wood>toolshed\", \"iron\"]\n[learner]\nmax_order = 2\n";
        let c = RunConfig::parse(text, "x", &[]).unwrap();
        assert_eq!(
            (
                c.high_actions().unwrap().len(),
                c.high_spec().unwrap().actions
            ),
            (3, 3)
        );
        assert_eq!(
            c.high_actions().unwrap().chain(1),
            crate::Chain::new(&[0, 3]).unwrap()
        );
    }
}
