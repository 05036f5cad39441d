//! The learner's checkpoints: online and target weights, Adam's moments and step, the update
//! count and a caller's metadata, written atomically with a checksum; resumed from the newest
//! complete one, falling back past damaged ones; non-finite weights never saved or loaded.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::adam::Adam;
use crate::learner::{Learner, LearnerConfig};
use crate::net::{self, Params};
use crate::spec::Spec;
use crate::{AgentError, Result};

impl Learner {
    /// Writes a complete checkpoint (online and target weights, Adam's moments and step, the
    /// update count and `extra` metadata) atomically: the tensors to a temp file renamed into
    /// place, then the metadata the same way — a checkpoint without its metadata is incomplete
    /// and never resumed. Keeps the `keep` newest.
    pub fn save_checkpoint(
        &self,
        dir: &Path,
        extra: serde_json::Value,
        keep: usize,
    ) -> Result<PathBuf> {
        let file_err = |p: &Path, e: &dyn std::fmt::Display| AgentError::File {
            path: p.display().to_string(),
            message: e.to_string(),
        };
        std::fs::create_dir_all(dir).map_err(|e| file_err(dir, &e))?;
        let stem = format!("ckpt-{:010}", self.updates);
        let tensors_path = dir.join(format!("{stem}.safetensors"));
        let mut map: HashMap<String, Tensor> = HashMap::new();
        let online = self.online();
        for (i, name) in net::names(&self.spec).iter().enumerate() {
            let shape = online.tensors[i].dims();
            map.insert(format!("online.{name}"), online.tensors[i].clone());
            map.insert(format!("target.{name}"), self.target.tensors[i].clone());
            map.insert(
                format!("adam_m.{name}"),
                Tensor::from_slice(&self.adam.m[i], shape, &Device::Cpu)?,
            );
            map.insert(
                format!("adam_v.{name}"),
                Tensor::from_slice(&self.adam.v[i], shape, &Device::Cpu)?,
            );
        }
        for (name, t) in &map {
            if !all_finite(t)? {
                return Err(AgentError::Invalid(format!(
                    "refusing to checkpoint non-finite weights ({name}) at update {}",
                    self.updates
                )));
            }
        }
        let tmp = dir.join(format!("{stem}.safetensors.tmp"));
        let meta_path = dir.join(format!("{stem}.json"));
        let meta_tmp = dir.join(format!("{stem}.json.tmp"));
        let write = || -> Result<()> {
            candle_core::safetensors::save(&map, &tmp).map_err(|e| file_err(&tmp, &e))?;
            let bytes = std::fs::read(&tmp).map_err(|e| file_err(&tmp, &e))?;
            std::fs::rename(&tmp, &tensors_path).map_err(|e| file_err(&tensors_path, &e))?;
            let meta = CheckpointMeta {
                format: CHECKPOINT_FORMAT,
                updates: self.updates,
                adam_t: self.adam.t,
                spec: self.spec,
                config: self.config,
                tensors: format!("{stem}.safetensors"),
                tensors_crc32: Some(crc32fast::hash(&bytes)),
                extra: extra.clone(),
            };
            std::fs::write(
                &meta_tmp,
                serde_json::to_vec_pretty(&meta).expect("metadata serialises"),
            )
            .map_err(|e| file_err(&meta_tmp, &e))?;
            std::fs::rename(&meta_tmp, &meta_path).map_err(|e| file_err(&meta_path, &e))
        };
        if let Err(e) = write() {
            // A full disk: the older checkpoints stay the newest complete ones; nothing of this
            // one is left (its tensors without metadata would only be skipped at resume).
            for p in [&tmp, &meta_tmp, &tensors_path] {
                let _ = std::fs::remove_file(p);
            }
            return Err(e);
        }
        for old in list_checkpoints(dir).into_iter().skip(keep.max(1)) {
            let _ = std::fs::remove_file(old.with_extension("safetensors"));
            let _ = std::fs::remove_file(old);
        }
        Ok(meta_path)
    }

    /// Resumes from the newest complete checkpoint in `dir` that fits `spec`; None when there is
    /// none. Incomplete or unreadable ones are skipped (and reported in the error list).
    pub fn resume(
        dir: &Path,
        spec: &Spec,
        config: LearnerConfig,
    ) -> Result<Option<(Learner, CheckpointMeta)>> {
        for meta_path in list_checkpoints(dir) {
            match load_checkpoint(&meta_path, spec) {
                Ok((online, target, m, v, meta)) => {
                    let mut adam = Adam::new(config.adam, &[]);
                    adam.m = m;
                    adam.v = v;
                    adam.t = meta.adam_t;
                    let learner = Learner::from_params(
                        online,
                        Some(target),
                        config,
                        Some(adam),
                        meta.updates,
                    )?;
                    return Ok(Some((learner, meta)));
                }
                Err(e) => tracing::warn!("skipping checkpoint {}: {e}", meta_path.display()),
            }
        }
        Ok(None)
    }
}

pub const CHECKPOINT_FORMAT: u32 = 1;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CheckpointMeta {
    pub format: u32,
    pub updates: u64,
    pub adam_t: u64,
    pub spec: Spec,
    pub config: LearnerConfig,
    pub tensors: String,
    /// CRC-32 of the tensors file (absent in checkpoints written before it was kept).
    #[serde(default)]
    pub tensors_crc32: Option<u32>,
    pub extra: serde_json::Value,
}

/// Checkpoint metadata files of `dir`, newest first.
pub fn list_checkpoints(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.extension().is_some_and(|x| x == "json")
                && p.file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with("ckpt-"))
        })
        .collect();
    v.sort();
    v.reverse();
    v
}

type Loaded = (Params, Params, Vec<Vec<f32>>, Vec<Vec<f32>>, CheckpointMeta);

/// A checkpoint's metadata file, parsed.
fn read_meta(meta_path: &Path) -> Result<CheckpointMeta> {
    let err = |m: String| AgentError::File {
        path: meta_path.display().to_string(),
        message: m,
    };
    let text = std::fs::read(meta_path).map_err(|e| err(e.to_string()))?;
    serde_json::from_slice(&text).map_err(|e| err(format!("bad metadata: {e}")))
}

fn load_checkpoint(meta_path: &Path, spec: &Spec) -> Result<Loaded> {
    load_checkpoint_with(meta_path, read_meta(meta_path)?, spec)
}

/// [`load_checkpoint`] with its metadata already read.
fn load_checkpoint_with(meta_path: &Path, mut meta: CheckpointMeta, spec: &Spec) -> Result<Loaded> {
    let err = |m: String| AgentError::File {
        path: meta_path.display().to_string(),
        message: m,
    };
    if meta.spec.width == 0 && meta.spec.view == crate::View::Grid {
        // Written before the spec named its layout: a grid view, whose cells are the layout's.
        (meta.spec.width, meta.spec.height) = (spec.width, spec.height);
    }
    if meta.format != CHECKPOINT_FORMAT {
        return Err(err(format!(
            "checkpoint format {} (this build reads {CHECKPOINT_FORMAT})",
            meta.format
        )));
    }
    if meta.spec != *spec {
        return Err(err(format!(
            "network {:?} does not fit this config's {:?}",
            meta.spec, spec
        )));
    }
    let tensors_path = meta_path.with_file_name(&meta.tensors);
    let bytes = std::fs::read(&tensors_path)
        .map_err(|e| err(format!("{}: {e}", tensors_path.display())))?;
    if let Some(crc) = meta.tensors_crc32 {
        if crc32fast::hash(&bytes) != crc {
            return Err(err(format!(
                "{} does not match its checksum: the file is damaged",
                tensors_path.display()
            )));
        }
    }
    let map = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)?;
    let shapes = net::shapes(spec);
    let take = |prefix: &str| -> Result<Vec<Tensor>> {
        net::names(spec)
            .iter()
            .zip(&shapes)
            .map(|(n, shape)| {
                let t = map
                    .get(&format!("{prefix}.{n}"))
                    .ok_or_else(|| err(format!("missing tensor {prefix}.{n}")))?;
                if t.dims() != shape.as_slice() {
                    return Err(err(format!(
                        "tensor {prefix}.{n} has shape {:?}, expected {shape:?}",
                        t.dims()
                    )));
                }
                Ok(t.clone())
            })
            .collect()
    };
    let host = |ts: Vec<Tensor>| -> Result<Vec<Vec<f32>>> {
        ts.iter()
            .map(|t| Ok(t.flatten_all()?.to_vec1::<f32>()?))
            .collect()
    };
    let online = Params {
        spec: *spec,
        tensors: take("online")?,
    };
    let target = Params {
        spec: *spec,
        tensors: take("target")?,
    };
    for (which, p) in [("online", &online), ("target", &target)] {
        for (name, t) in net::names(spec).iter().zip(&p.tensors) {
            if !all_finite(t)? {
                return Err(err(format!("non-finite weights in {which}.{name}")));
            }
        }
    }
    let m = host(take("adam_m")?)?;
    let v = host(take("adam_v")?)?;
    Ok((online, target, m, v, meta))
}

fn all_finite(t: &Tensor) -> Result<bool> {
    Ok(t.flatten_all()?
        .to_vec1::<f32>()?
        .iter()
        .all(|x| x.is_finite()))
}

/// Loads just the online weights of a checkpoint (the executor's `checkpoint` option, `sos eval`).
pub fn load_policy(path: &Path, spec: &Spec) -> Result<Params> {
    Ok(load_policy_with_meta(path, spec)?.0)
}

/// The online weights of a checkpoint (a metadata file, or a folder: its newest complete one)
/// and its metadata.
pub fn load_policy_with_meta(path: &Path, spec: &Spec) -> Result<(Params, CheckpointMeta)> {
    let meta_path = if path.is_dir() {
        list_checkpoints(path)
            .into_iter()
            .next()
            .ok_or_else(|| AgentError::File {
                path: path.display().to_string(),
                message: "no complete checkpoint here".into(),
            })?
    } else {
        path.to_path_buf()
    };
    let (online, _, _, _, meta) = load_checkpoint(&meta_path, spec)?;
    Ok((online, meta))
}

/// The newest complete checkpoint in `dir`, its online weights read with the network its own
/// metadata describes (for tools that take any checkpoint: the examples' evaluations).
pub fn load_newest_as_saved(dir: &Path) -> Result<(PathBuf, Params, CheckpointMeta)> {
    let newest = list_checkpoints(dir)
        .into_iter()
        .next()
        .ok_or_else(|| AgentError::File {
            path: dir.display().to_string(),
            message: "no complete checkpoint here".into(),
        })?;
    let meta = read_meta(&newest)?;
    let spec = meta.spec;
    let (online, _, _, _, meta) = load_checkpoint_with(&newest, meta, &spec)?;
    Ok((newest, online, meta))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::Item;
    use crate::spec::Chain;

    /// The object set encoder's weights train, checkpoint and resume with the rest, and a
    /// checkpoint of a network with one does not load as a network without it.
    #[test]
    fn an_object_encoder_network_trains_checkpoints_and_resumes() {
        let config = sim::EnvConfig::new(sim::Task::parse(sim::Domain::Crafting, "wood").unwrap());
        let plain = Spec::new(&config, 2, 2, 8)
            .unwrap()
            .with_view(crate::spec::View::EgocentricSectors);
        let spec = plain.with_objects(3);
        let dir = std::env::temp_dir().join(format!("sos-ckpt-objects-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut learner = Learner::new(spec, LearnerConfig::default(), 1).unwrap();
        let before = learner.flat_weights();
        let mut rng = sim::Rng::new(3);
        let env = sim::Env::new(&config, &mut rng);
        let mut obs = vec![0u8; config.obs_len()];
        env.write_obs(&mut obs);
        let item = Item::skill_step(&obs, 2, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0], Chain::single(0));
        learner.update(&[item], &[]).unwrap();
        let after = learner.flat_weights();
        let ctx_from = crate::net::param_count(&plain);
        assert!(
            before[ctx_from..]
                .iter()
                .zip(&after[ctx_from..])
                .any(|(a, b)| a != b),
            "an update moves the object set encoder's weights"
        );
        learner
            .save_checkpoint(&dir, serde_json::json!({}), 2)
            .unwrap();
        let (resumed, meta) = Learner::resume(&dir, &spec, LearnerConfig::default())
            .unwrap()
            .expect("the checkpoint");
        assert_eq!((meta.updates, resumed.flat_weights()), (1, after));
        let e = load_policy(&dir, &plain).unwrap_err().to_string();
        assert!(e.contains("does not fit"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A checkpoint whose tensors were overwritten (0xFF: NaN) is refused by its checksum and
    /// resuming falls back to the previous one; with the checksum rewritten to match, its NaN
    /// weights are refused instead; NaN weights are never checkpointed or trained on.
    #[test]
    fn damaged_checkpoints_are_refused_and_nan_never_saved() {
        let config = sim::EnvConfig::new(sim::Task::parse(sim::Domain::Placement, "both").unwrap());
        let spec = Spec::new(&config, 2, 2, 8).unwrap();
        let dir = std::env::temp_dir().join(format!("sos-ckpt-damage-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut learner = Learner::new(spec, LearnerConfig::default(), 1).unwrap();
        learner
            .save_checkpoint(&dir, serde_json::json!({}), 2)
            .unwrap();
        let obs = vec![1u8; spec.obs_len()];
        let item = Item::skill_step(&obs, 2, [0.0; 6], Chain::single(0));
        learner.update(&[item], &[]).unwrap();
        let newest = learner
            .save_checkpoint(&dir, serde_json::json!({}), 2)
            .unwrap();
        let tensors = newest.with_extension("safetensors");
        let mut bytes = std::fs::read(&tensors).unwrap();
        let n = bytes.len();
        bytes[n - 256..].fill(0xFF);
        std::fs::write(&tensors, &bytes).unwrap();
        let e = load_policy(&newest, &spec).unwrap_err().to_string();
        assert!(e.contains("checksum"), "{e}");
        let (_, meta) = Learner::resume(&dir, &spec, LearnerConfig::default())
            .unwrap()
            .expect("the older checkpoint");
        assert_eq!(
            meta.updates, 0,
            "resumed from the previous, good checkpoint"
        );
        let mut meta: CheckpointMeta =
            serde_json::from_slice(&std::fs::read(&newest).unwrap()).unwrap();
        meta.tensors_crc32 = Some(crc32fast::hash(&bytes));
        std::fs::write(&newest, serde_json::to_vec(&meta).unwrap()).unwrap();
        let e = load_policy(&newest, &spec).unwrap_err().to_string();
        assert!(e.contains("non-finite weights"), "{e}");
        let n = crate::net::param_count(&spec);
        let e = Params::from_flat(&spec, &vec![f32::NAN; n])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("non-finite weights are refused"),
            "weights arriving on the bus: {e}"
        );
        let mut nan = Params::from_flat(&spec, &vec![0.0; n]).unwrap();
        nan.tensors[0] = nan.tensors[0].affine(0.0, f64::NAN).unwrap();
        let mut bad = Learner::with_weights(nan.clone(), nan, LearnerConfig::default()).unwrap();
        let e = bad
            .save_checkpoint(&dir, serde_json::json!({}), 2)
            .unwrap_err()
            .to_string();
        assert!(e.contains("non-finite"), "{e}");
        let e = bad.update(&[item], &[]).unwrap_err().to_string();
        assert!(e.contains("non-finite loss"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
