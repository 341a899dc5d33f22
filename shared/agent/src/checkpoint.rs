//! Checkpoints: every network, target, optimiser moment, α, the RNG and the counters, as a
//! safetensors file plus a JSON manifest (format version, config, shapes, checksums) and the
//! config as TOML, in one directory per checkpoint.
//!
//! Writes are atomic: a checkpoint is assembled in a hidden temporary directory, its files are
//! synced, and only then is it renamed into place and named in `LATEST` (itself replaced by a
//! rename). A crash at any point leaves the previous checkpoint and `LATEST` intact.

use std::collections::BTreeMap;
use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use rand_chacha::ChaCha8Rng;
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};

use crate::config::DvacConfig;
use crate::dvac::{Dvac, params};
use crate::nets::{COST_CRITIC, Layers, LogStdBounds, critic_members};
use crate::optim::{Moments, ScalarAdam};
use crate::policy::{CostModel, Policy, PolicyShape};
use crate::trust_agent::TrustAgent;

/// Identifies the manifest's format.
pub const FORMAT: &str = "dvac-checkpoint";
/// Version of the checkpoint layout this build reads and writes.
pub const FORMAT_VERSION: u32 = 1;
/// Tensor file of a checkpoint directory.
pub const WEIGHTS_FILE: &str = "weights.safetensors";
/// The optional replay-buffer snapshot beside the weights (see `Replay::to_safetensors`).
pub const REPLAY_FILE: &str = "replay.safetensors";
/// A fixed-size sample of replay states beside the weights, so that the λ search (method
/// "replay") works from the checkpoint alone (see [`encode_states`]).
pub const STATES_FILE: &str = "states.safetensors";
/// States the learner stores in [`STATES_FILE`] (fewer while the replay holds fewer).
pub const STATE_SAMPLE: usize = 4096;
/// Manifest file of a checkpoint directory.
pub const MANIFEST_FILE: &str = "manifest.json";
/// The hyperparameters, as TOML, beside the weights.
pub const CONFIG_FILE: &str = "config.toml";
/// File in the checkpoint root naming the newest complete checkpoint.
pub const LATEST_FILE: &str = "LATEST";

/// Shape and checksum of one stored tensor.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TensorEntry {
    /// Dimensions.
    pub shape: Vec<usize>,
    /// FNV-1a 64 of the little-endian bytes, hex.
    pub fnv1a64: String,
}

/// The manifest of a checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Always [`FORMAT`].
    pub format: String,
    /// Layout version.
    pub format_version: u32,
    /// Observation width the networks take.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// The hyperparameters.
    pub config: DvacConfig,
    /// Updates applied.
    pub updates: u64,
    /// Caller counters (env steps, policy version, …).
    pub counters: BTreeMap<String, u64>,
    /// log α.
    pub log_alpha: f64,
    /// Adam state of log α.
    pub alpha_adam: ScalarAdam,
    /// Adam steps of the policy optimiser.
    pub policy_adam_steps: u64,
    /// Adam steps of the critic optimiser.
    pub critic_adam_steps: u64,
    /// The learner's random generator, so that a resumed run continues the same stream.
    pub rng: ChaCha8Rng,
    /// Every tensor in the weights file.
    pub tensors: BTreeMap<String, TensorEntry>,
    /// The baselines' λ and SAC-PID's controller state (absent for DVAC).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub multiplier: Option<crate::Multiplier>,
    /// Where a gated λ hold stands (absent for a fixed hold, and in checkpoints from before
    /// the gate: those read as a fixed hold's empty state).
    #[serde(default, skip_serializing_if = "crate::Hold::is_empty")]
    pub hold: crate::Hold,
}

impl Manifest {
    /// The baselines' λ at the checkpoint, as [`Dvac::lambda`] gives it; `None` for DVAC.
    pub fn lambda(&self) -> Option<f64> {
        if self.config.algorithm.traits().trust_region() {
            // The trust regions' policy is the universal network with its λ input at 0.
            return Some(0.0);
        }
        let held = self.hold.holds(&self.config, self.updates);
        self.multiplier.as_ref().map(|m| m.acting_lambda(held))
    }
}

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// A file system operation failed.
    #[error("{path}: {source}")]
    Io {
        /// The path involved.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// No checkpoint is there.
    #[error("no checkpoint in {0}")]
    Missing(PathBuf),
    /// The manifest is unreadable or of another format.
    #[error("manifest {path}: {reason}")]
    Manifest {
        /// The manifest path.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The weights file is not valid safetensors (truncated, overwritten, …).
    #[error("weights file {path} is corrupt: {reason}")]
    Weights {
        /// The weights path.
        path: PathBuf,
        /// What the parser found.
        reason: String,
    },
    /// A replay snapshot could not be written ([`stage_replay`]).
    #[error("replay snapshot {path}: {source}")]
    Replay {
        /// The file being written.
        path: PathBuf,
        /// What failed.
        source: crate::replay::ReplayError,
    },
    /// One tensor is missing, of the wrong shape or type, or fails its checksum.
    #[error("tensor {name}: {reason}")]
    Tensor {
        /// Tensor name.
        name: String,
        /// What is wrong.
        reason: String,
    },
    /// Policy weights that do not fit.
    #[error(transparent)]
    PolicyWeights(#[from] crate::policy::WeightsError),
    /// The checkpoint is valid but was made for another run.
    #[error("checkpoint does not fit this run: {0}")]
    Incompatible(String),
    /// Tensor conversion failed.
    #[error("tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),
    /// The stored config could not rebuild the agent.
    #[error(transparent)]
    Agent(#[from] crate::error::AgentError),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io { path: path.to_path_buf(), source }
}

fn fnv1a64(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("{h:016x}")
}

fn f32_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn tensor_values(t: &Tensor) -> Result<Vec<f32>, CheckpointError> {
    Ok(t.flatten_all()?.to_vec1::<f32>()?)
}

/// A stored tensor: name, shape, values.
type Stored = (String, Vec<usize>, Vec<f32>);

/// Every tensor of the agent's state, by name, with shape and values.
fn collect(agent: &Dvac) -> Result<Vec<Stored>, CheckpointError> {
    let mut out = Vec::new();
    for (name, t) in agent.named_tensors() {
        out.push((name, t.dims().to_vec(), tensor_values(&t)?));
    }
    let moments =
        [("policy", &agent.policy, &agent.policy_opt.moments), ("critic", &agent.critic, &agent.critic_opt.moments)];
    for (net_name, net, moments) in moments {
        for ((name, var), m) in net.named_params().into_iter().zip(moments.iter()) {
            let shape = var.as_tensor().dims().to_vec();
            out.push((format!("{net_name}.{name}.adam_m"), shape.clone(), m.m.clone()));
            out.push((format!("{net_name}.{name}.adam_v"), shape, m.v.clone()));
        }
    }
    Ok(out)
}

/// A file stored in a checkpoint directory beside the weights ([`save_with`]).
#[derive(Clone, Copy, Debug)]
pub enum Extra<'a> {
    /// These bytes, written and synced.
    Bytes(&'a [u8]),
    /// The file written by [`stage_replay`] (or any file in the checkpoint root), synced and
    /// moved in by a rename: a large file need not be held in memory.
    Staged(&'a Path),
}

/// Prefix of the files [`stage_replay`] writes in a checkpoint root (suffix: the process id).
const STAGED_PREFIX: &str = ".tmp-stage-";

/// Writes `replay`'s snapshot ([`Replay::write_safetensors`](crate::replay::Replay::write_safetensors),
/// no copy of the buffer) to a hidden file in `root`, to be moved into the next checkpoint
/// with [`Extra::Staged`]. The caller holds the replay still while it is written (the
/// learner: under its replay lock, so that the snapshot and the counters agree); the sync
/// waits for [`save_with`]. A writer that died leaves the file to the next one's pruning.
///
/// # Errors
/// [`CheckpointError::Io`] when `root` is not writable; [`CheckpointError::Replay`] naming the
/// file when the write fails part-way.
pub fn stage_replay(root: &Path, replay: &crate::replay::Replay) -> Result<PathBuf, CheckpointError> {
    fs::create_dir_all(root).map_err(io(root))?;
    let path = root.join(format!("{STAGED_PREFIX}{REPLAY_FILE}-{}", std::process::id()));
    let file = File::create(&path).map_err(io(&path))?;
    let mut out = std::io::BufWriter::with_capacity(1 << 20, file);
    replay.write_safetensors(&mut out).map_err(|source| CheckpointError::Replay { path: path.clone(), source })?;
    out.flush().map_err(io(&path))?;
    Ok(path)
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let mut file = File::create(path).map_err(io(path))?;
    file.write_all(bytes).map_err(io(path))?;
    file.sync_all().map_err(io(path))
}

/// Writes a checkpoint of `agent` with the caller's `counters` under `root` as
/// `root/ckpt-<updates>/`, points `root/LATEST` at it, and keeps the `keep` newest.
///
/// # Errors
/// [`CheckpointError::Io`] when the directory is not writable (the previous checkpoint stays).
pub fn save(
    agent: &Dvac,
    root: &Path,
    counters: &BTreeMap<String, u64>,
    keep: usize,
) -> Result<PathBuf, CheckpointError> {
    save_with(agent, root, counters, keep, &[])
}

/// [`save`] with `extra` files (plain names, e.g. [`REPLAY_FILE`]) written or moved into the
/// checkpoint directory before it is renamed into place, so that they are as atomic as the
/// weights.
///
/// # Errors
/// As [`save`]; [`CheckpointError::Manifest`] for an extra name that is not a plain file name
/// or collides with the checkpoint's own files.
pub fn save_with(
    agent: &Dvac,
    root: &Path,
    counters: &BTreeMap<String, u64>,
    keep: usize,
    extra: &[(&str, Extra<'_>)],
) -> Result<PathBuf, CheckpointError> {
    let manifest = Manifest {
        format: FORMAT.into(),
        format_version: FORMAT_VERSION,
        obs_dim: agent.obs_dim,
        act_dim: agent.act_dim,
        config: agent.config.clone(),
        updates: agent.updates,
        counters: counters.clone(),
        log_alpha: agent.log_alpha,
        alpha_adam: agent.alpha_opt,
        policy_adam_steps: agent.policy_opt.steps,
        critic_adam_steps: agent.critic_opt.steps,
        rng: agent.rng.clone(),
        tensors: BTreeMap::new(),
        multiplier: agent.multiplier.clone(),
        hold: agent.hold.clone(),
    };
    write_checkpoint(root, collect(agent)?, manifest, keep, extra)
}

/// [`save_with`] for a trust-region baseline: the policy (named as DVAC's, so that actors and
/// evaluation read it alike), both value networks and their Adam state, the generator and
/// the update count. OffTRC's replay is not stored: a resumed run refills it.
///
/// # Errors
/// As [`save_with`].
pub fn save_trust(
    agent: &TrustAgent,
    root: &Path,
    counters: &BTreeMap<String, u64>,
    keep: usize,
    extra: &[(&str, Extra<'_>)],
) -> Result<PathBuf, CheckpointError> {
    let nets = agent.nets();
    let mut tensors = Vec::new();
    for (name, var) in nets.policy.named_params() {
        let t = var.as_tensor();
        tensors.push((format!("policy.{name}"), t.dims().to_vec(), tensor_values(t)?));
    }
    for ((name, var), m) in nets.values.net.named_params().into_iter().zip(&nets.values.opt.moments) {
        let t = var.as_tensor();
        let shape = t.dims().to_vec();
        tensors.push((format!("value.{name}"), shape.clone(), tensor_values(t)?));
        tensors.push((format!("value.{name}.adam_m"), shape.clone(), m.m.clone()));
        tensors.push((format!("value.{name}.adam_v"), shape, m.v.clone()));
    }
    let manifest = Manifest {
        format: FORMAT.into(),
        format_version: FORMAT_VERSION,
        obs_dim: nets.shape.obs_dim,
        act_dim: nets.shape.act_dim,
        config: agent.config().clone(),
        updates: agent.updates(),
        counters: counters.clone(),
        log_alpha: 0.0,
        alpha_adam: ScalarAdam::default(),
        policy_adam_steps: 0,
        critic_adam_steps: nets.values.opt.steps,
        rng: nets.rng.clone(),
        tensors: BTreeMap::new(),
        multiplier: None,
        hold: crate::Hold::default(),
    };
    write_checkpoint(root, tensors, manifest, keep, extra)
}

/// Loads a trust-region baseline's checkpoint ([`save_trust`]), its budget spread over
/// episodes of `horizon` steps, verifying every tensor as [`load`] does.
///
/// # Errors
/// As [`load`]; [`CheckpointError::Agent`] when the checkpoint is an actor-critic's.
pub fn load_trust(dir: &Path, horizon: u32) -> Result<(TrustAgent, Manifest), CheckpointError> {
    let manifest = read_manifest(dir)?;
    let path = dir.join(WEIGHTS_FILE);
    let bytes = fs::read(&path).map_err(io(&path))?;
    let file = SafeTensors::deserialize(&bytes)
        .map_err(|e| CheckpointError::Weights { path: path.clone(), reason: e.to_string() })?;
    let mut agent = TrustAgent::new(manifest.config.clone(), manifest.obs_dim, manifest.act_dim, horizon)?;
    let read = |name: &str, shape: &[usize]| read_listed(&file, &manifest, name, shape);
    let nets = agent.nets_mut();
    for (name, var) in nets.policy.named_params() {
        let shape = var.as_tensor().dims().to_vec();
        var.set(&Tensor::from_vec(read(&format!("policy.{name}"), &shape)?, shape.as_slice(), &Device::Cpu)?)?;
    }
    let mut moments = Vec::new();
    for (name, var) in nets.values.net.named_params() {
        let shape = var.as_tensor().dims().to_vec();
        var.set(&Tensor::from_vec(read(&format!("value.{name}"), &shape)?, shape.as_slice(), &Device::Cpu)?)?;
        moments.push(Moments {
            m: read(&format!("value.{name}.adam_m"), &shape)?,
            v: read(&format!("value.{name}.adam_v"), &shape)?,
        });
    }
    nets.values.opt.moments = moments;
    nets.values.opt.steps = manifest.critic_adam_steps;
    nets.rng = manifest.rng.clone();
    agent.set_updates(manifest.updates);
    Ok((agent, manifest))
}

/// Writes `tensors` and `manifest` (its tensor list filled in here) as `root/ckpt-<updates>/`
/// with `extra` files, atomically, and prunes to the `keep` newest.
fn write_checkpoint(
    root: &Path,
    tensors: Vec<Stored>,
    mut manifest: Manifest,
    keep: usize,
    extra: &[(&str, Extra<'_>)],
) -> Result<PathBuf, CheckpointError> {
    fs::create_dir_all(root).map_err(io(root))?;
    for (file, _) in extra {
        let plain = !file.is_empty() && !file.starts_with('.') && !file.contains(['/', '\\']);
        if !plain || [WEIGHTS_FILE, MANIFEST_FILE, CONFIG_FILE].contains(file) {
            return Err(CheckpointError::Manifest {
                path: root.join(file),
                reason: "not a usable extra file name".into(),
            });
        }
    }
    // A directory of the same name (e.g. left by a crash before LATEST was updated, or the
    // checkpoint LATEST names when no update happened since) is never removed: the new one
    // gets a suffix.
    let base = format!("ckpt-{:012}", manifest.updates);
    let mut name = base.clone();
    let mut n = 1;
    while root.join(&name).exists() {
        name = format!("{base}-{n}");
        n += 1;
    }
    let tmp = root.join(format!(".tmp-{name}-{}", std::process::id()));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    fs::create_dir(&tmp).map_err(io(&tmp))?;

    let mut encoded: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::with_capacity(tensors.len());
    for (name, shape, values) in tensors {
        let bytes = f32_bytes(&values);
        manifest.tensors.insert(name.clone(), TensorEntry { shape: shape.clone(), fnv1a64: fnv1a64(&bytes) });
        encoded.push((name, shape, bytes));
    }
    let views = encoded
        .iter()
        .map(|(name, shape, bytes)| TensorView::new(Dtype::F32, shape.clone(), bytes).map(|v| (name.clone(), v)))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| CheckpointError::Weights { path: tmp.join(WEIGHTS_FILE), reason: e.to_string() })?;
    let weights = safetensors::serialize(views, None)
        .map_err(|e| CheckpointError::Weights { path: tmp.join(WEIGHTS_FILE), reason: e.to_string() })?;
    let manifest_json = serde_json::to_vec_pretty(&manifest)
        .map_err(|e| CheckpointError::Manifest { path: tmp.join(MANIFEST_FILE), reason: e.to_string() })?;
    write_synced(&tmp.join(WEIGHTS_FILE), &weights)?;
    write_synced(&tmp.join(CONFIG_FILE), manifest.config.to_toml().as_bytes())?;
    for (file, content) in extra {
        let dest = tmp.join(file);
        match content {
            Extra::Bytes(bytes) => write_synced(&dest, bytes)?,
            Extra::Staged(staged) => {
                File::open(staged).and_then(|f| f.sync_all()).map_err(io(staged))?;
                fs::rename(staged, &dest).map_err(io(&dest))?;
            }
        }
    }
    write_synced(&tmp.join(MANIFEST_FILE), &manifest_json)?;

    let dest = root.join(&name);
    fs::rename(&tmp, &dest).map_err(io(&dest))?;
    let latest_tmp = root.join(format!(".{LATEST_FILE}.tmp"));
    write_synced(&latest_tmp, name.as_bytes())?;
    fs::rename(&latest_tmp, root.join(LATEST_FILE)).map_err(io(root))?;
    if let Ok(dir) = File::open(root) {
        // Persist the renames; a failure here only risks them, not the old checkpoint.
        let _ = dir.sync_all();
    }
    prune(root, &dest, keep.max(1))?;
    Ok(dest)
}

/// Keeps `current` (the checkpoint just written, which LATEST names) and the `keep − 1` newest
/// others; removes the temporary directories and staged files of writers that died mid-write
/// (another process id: one learner per directory).
fn prune(root: &Path, current: &Path, keep: usize) -> Result<(), CheckpointError> {
    let own_suffix = format!("-{}", std::process::id());
    let mut dirs = Vec::new();
    for entry in fs::read_dir(root).map_err(io(root))?.filter_map(Result::ok) {
        let path = entry.path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()).map(str::to_owned) else { continue };
        if !path.is_dir() {
            if name.starts_with(STAGED_PREFIX) && !name.ends_with(&own_suffix) {
                fs::remove_file(&path).map_err(io(&path))?;
            }
            continue;
        }
        if name.starts_with(".tmp-ckpt-") && !name.ends_with(&own_suffix) {
            fs::remove_dir_all(&path).map_err(io(&path))?;
        } else if name.starts_with("ckpt-") && path != current {
            dirs.push(path);
        }
    }
    dirs.sort();
    let excess = dirs.len().saturating_sub(keep - 1);
    for old in &dirs[..excess] {
        fs::remove_dir_all(old).map_err(io(old))?;
    }
    Ok(())
}

/// The checkpoint `root/LATEST` names, if any.
///
/// # Errors
/// [`CheckpointError::Io`] when `LATEST` exists but cannot be read.
pub fn latest(root: &Path) -> Result<Option<PathBuf>, CheckpointError> {
    let pointer = root.join(LATEST_FILE);
    if !pointer.exists() {
        return Ok(None);
    }
    let name = fs::read_to_string(&pointer).map_err(io(&pointer))?;
    Ok(Some(root.join(name.trim())))
}

/// The checkpoint directory `path` names: itself when it holds a manifest, else the one its
/// `LATEST` names (a checkpoint root).
///
/// # Errors
/// [`CheckpointError::Missing`] when neither is there, [`CheckpointError::Io`] for an
/// unreadable `LATEST`.
pub fn resolve(path: &Path) -> Result<PathBuf, CheckpointError> {
    if path.join(MANIFEST_FILE).is_file() {
        return Ok(path.to_path_buf());
    }
    latest(path)?.ok_or_else(|| CheckpointError::Missing(path.to_path_buf()))
}

/// Reads the manifest of the checkpoint directory `dir`.
///
/// # Errors
/// [`CheckpointError::Missing`], or [`CheckpointError::Manifest`] for an unreadable or foreign
/// manifest or another format version.
pub fn read_manifest(dir: &Path) -> Result<Manifest, CheckpointError> {
    let path = dir.join(MANIFEST_FILE);
    if !path.exists() {
        return Err(CheckpointError::Missing(dir.to_path_buf()));
    }
    let bytes = fs::read(&path).map_err(io(&path))?;
    // Check the format before the whole schema, so another version says so plainly.
    let head: serde_json::Value = serde_json::from_slice(&bytes)
        .map_err(|e| CheckpointError::Manifest { path: path.clone(), reason: e.to_string() })?;
    if head.get("format").and_then(|f| f.as_str()) != Some(FORMAT) {
        return Err(CheckpointError::Manifest { path, reason: format!("not a {FORMAT} manifest") });
    }
    let version = head.get("format_version").and_then(serde_json::Value::as_u64);
    if version != Some(u64::from(FORMAT_VERSION)) {
        return Err(CheckpointError::Manifest {
            path,
            reason: format!("format version {version:?}, this build reads version {FORMAT_VERSION}"),
        });
    }
    serde_json::from_value(head).map_err(|e| CheckpointError::Manifest { path, reason: e.to_string() })
}

/// Loads the checkpoint directory `dir` into a new agent, verifying every tensor's presence,
/// type, shape and checksum.
///
/// # Errors
/// Any [`CheckpointError`], naming the file or tensor at fault.
pub fn load(dir: &Path) -> Result<(Dvac, Manifest), CheckpointError> {
    let manifest = read_manifest(dir)?;
    let path = dir.join(WEIGHTS_FILE);
    let bytes = fs::read(&path).map_err(io(&path))?;
    let file = SafeTensors::deserialize(&bytes)
        .map_err(|e| CheckpointError::Weights { path: path.clone(), reason: e.to_string() })?;
    let mut agent = Dvac::new(manifest.config.clone(), manifest.obs_dim, manifest.act_dim)?;

    let read = |name: &str, shape: &[usize]| read_listed(&file, &manifest, name, shape);
    let as_tensor = |values: Vec<f32>, shape: &[usize]| Tensor::from_vec(values, shape, &Device::Cpu);

    for (net_name, net) in [("policy", &agent.policy), ("critic", &agent.critic)] {
        for (name, var) in net.named_params() {
            let shape = var.as_tensor().dims().to_vec();
            var.set(&as_tensor(read(&format!("{net_name}.{name}"), &shape)?, &shape)?)?;
        }
    }
    let target = &mut agent.critic_target;
    for (i, t) in target.weights.iter_mut().enumerate() {
        let shape = t.dims().to_vec();
        *t = as_tensor(read(&format!("critic_target.w{i}"), &shape)?, &shape)?;
    }
    for (i, t) in target.biases.iter_mut().enumerate() {
        let shape = t.dims().to_vec();
        *t = as_tensor(read(&format!("critic_target.b{i}"), &shape)?, &shape)?;
    }
    let mut restored: Vec<Vec<Moments>> = Vec::new();
    for (net_name, net) in [("policy", &agent.policy), ("critic", &agent.critic)] {
        let mut moments = Vec::new();
        for (name, var) in net.named_params() {
            let shape = var.as_tensor().dims().to_vec();
            moments.push(Moments {
                m: read(&format!("{net_name}.{name}.adam_m"), &shape)?,
                v: read(&format!("{net_name}.{name}.adam_v"), &shape)?,
            });
        }
        restored.push(moments);
    }
    agent.critic_opt.moments = restored.pop().unwrap_or_default();
    agent.policy_opt.moments = restored.pop().unwrap_or_default();
    debug_assert_eq!(agent.policy_opt.moments.len(), params(&agent.policy).len());
    agent.policy_opt.steps = manifest.policy_adam_steps;
    agent.critic_opt.steps = manifest.critic_adam_steps;
    agent.log_alpha = manifest.log_alpha;
    agent.alpha_opt = manifest.alpha_adam;
    agent.rng = manifest.rng.clone();
    agent.updates = manifest.updates;
    if manifest.multiplier.is_some() != agent.multiplier.is_some() {
        let reason = format!(
            "algorithm {} {} a λ multiplier, but the manifest {}",
            manifest.config.algorithm.name(),
            if agent.multiplier.is_some() { "needs" } else { "has no" },
            if manifest.multiplier.is_some() { "carries one" } else { "has none" }
        );
        return Err(CheckpointError::Manifest { path: dir.join(MANIFEST_FILE), reason });
    }
    agent.multiplier = manifest.multiplier.clone();
    agent.hold = manifest.hold.clone();
    Ok((agent, manifest))
}

/// The float32 values of tensor `name` of a checkpoint's weights file, checked against the
/// manifest (listed, of `shape`, its checksum).
fn read_listed(
    file: &SafeTensors<'_>,
    manifest: &Manifest,
    name: &str,
    shape: &[usize],
) -> Result<Vec<f32>, CheckpointError> {
    let bad = |reason: String| CheckpointError::Tensor { name: name.to_owned(), reason };
    let entry = manifest.tensors.get(name).ok_or_else(|| bad("not listed in the manifest".into()))?;
    let view = file.tensor(name).map_err(|_| bad("missing from the weights file".into()))?;
    if view.dtype() != Dtype::F32 {
        return Err(bad(format!("dtype {:?}, expected F32", view.dtype())));
    }
    if view.shape() != shape || entry.shape != shape {
        return Err(bad(format!("shape {:?} in the file, {shape:?} expected by the config", view.shape())));
    }
    if fnv1a64(view.data()) != entry.fnv1a64 {
        return Err(bad("checksum mismatch: the data was changed after it was written".into()));
    }
    Ok(view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

/// The policy, the twins and the cost critic of the checkpoint in `dir`, and its manifest: what
/// evaluation, calibration and the λ search need, without building the learner (its targets
/// and optimiser moments stay on disk). Every tensor read is checked as [`load`] checks it.
///
/// # Errors
/// As [`load`]: a missing or corrupt manifest or weights file, a tensor of the wrong shape or
/// checksum.
pub fn load_cost_model(dir: &Path) -> Result<(CostModel, Manifest), CheckpointError> {
    let manifest = read_manifest(dir)?;
    manifest.config.validate().map_err(crate::error::AgentError::from)?;
    let path = dir.join(WEIGHTS_FILE);
    let bytes = fs::read(&path).map_err(io(&path))?;
    let file = SafeTensors::deserialize(&bytes)
        .map_err(|e| CheckpointError::Weights { path: path.clone(), reason: e.to_string() })?;
    let c = &manifest.config;
    let (min, max) = c.policy_log_std();
    let shape = PolicyShape {
        obs_dim: manifest.obs_dim,
        act_dim: manifest.act_dim,
        hidden: c.policy_hidden().to_vec(),
        bounds: LogStdBounds { min, max },
    };
    let mut policy = Vec::new();
    for (name, dims) in shape.tensors() {
        policy.push(Tensor::from_vec(read_listed(&file, &manifest, &name, &dims)?, dims.as_slice(), &Device::Cpu)?);
    }
    let policy = Policy::from_tensors(policy, shape);
    if c.algorithm.traits().trust_region() {
        // No cost critic: its values are state values, not Q_c of a λ.
        return Ok((CostModel::policy_only(policy), manifest));
    }
    let mut sizes = vec![manifest.obs_dim + manifest.act_dim + 1];
    sizes.extend(&c.hidden);
    sizes.push(1);
    let (mut twins, mut cost_critic) =
        (Layers { weights: vec![], biases: vec![] }, Layers { weights: vec![], biases: vec![] });
    let (members, cost) = (critic_members(c.cost_critics), c.cost_critics);
    for (i, pair) in sizes.windows(2).enumerate() {
        let (w_dims, b_dims) = ([members, pair[0], pair[1]], [members, 1, pair[1]]);
        let w =
            Tensor::from_vec(read_listed(&file, &manifest, &format!("critic.w{i}"), &w_dims)?, &w_dims, &Device::Cpu)?;
        let b =
            Tensor::from_vec(read_listed(&file, &manifest, &format!("critic.b{i}"), &b_dims)?, &b_dims, &Device::Cpu)?;
        for (layers, (start, len)) in [(&mut twins, (0, COST_CRITIC)), (&mut cost_critic, (COST_CRITIC, cost))] {
            layers.weights.push(w.narrow(0, start, len)?.contiguous()?);
            layers.biases.push(b.narrow(0, start, len)?.contiguous()?);
        }
    }
    let model = CostModel::new(policy, twins, cost_critic);
    Ok((model, manifest))
}

/// The policy network alone as a safetensors file (`policy.w<i>`, `policy.b<i>`, float32): the
/// blob the learner broadcasts to actors (`PolicyWeights.safetensors` in the wire protocol).
///
/// # Errors
/// Tensor conversion failures.
pub fn policy_weights(agent: &Dvac) -> Result<Vec<u8>, CheckpointError> {
    encode_policy(&agent.policy)
}

/// [`policy_weights`] of a trust-region baseline: the same names and layout.
///
/// # Errors
/// Tensor conversion failures.
pub fn trust_policy_weights(agent: &TrustAgent) -> Result<Vec<u8>, CheckpointError> {
    encode_policy(&agent.nets().policy)
}

fn encode_policy(policy: &crate::nets::Ensemble) -> Result<Vec<u8>, CheckpointError> {
    let mut encoded: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, var) in policy.named_params() {
        let t = var.as_tensor();
        encoded.push((format!("policy.{name}"), t.dims().to_vec(), f32_bytes(&tensor_values(t)?)));
    }
    let bad =
        |e: safetensors::SafeTensorError| CheckpointError::Tensor { name: "policy".into(), reason: e.to_string() };
    let views = encoded
        .iter()
        .map(|(name, shape, bytes)| TensorView::new(Dtype::F32, shape.clone(), bytes).map(|v| (name.clone(), v)))
        .collect::<Result<Vec<_>, _>>()
        .map_err(bad)?;
    safetensors::serialize(views, None).map_err(bad)
}

/// Replaces the policy of `agent` with the one in `bytes` (from [`policy_weights`]), checking
/// that every tensor is there, float32, of this agent's shape and finite. On error the agent's
/// policy is unchanged.
///
/// # Errors
/// [`CheckpointError::Weights`] for bytes that are not safetensors, [`CheckpointError::Tensor`]
/// naming the first tensor at fault.
pub fn load_policy_weights(agent: &mut Dvac, bytes: &[u8]) -> Result<(), CheckpointError> {
    let tensors = crate::policy::decode(bytes, &agent.policy_shape())?;
    for ((_, var), tensor) in agent.policy.named_params().into_iter().zip(tensors) {
        var.set(&tensor)?;
    }
    Ok(())
}

/// `n × obs_dim` states (flat, row-major) as a safetensors file with the float32 tensors
/// `states` of shape `[n, obs_dim]` and `lambda` of shape `[n]`, the λ each state was acted with
/// ([`UNKNOWN_LAMBDA`](crate::replay::UNKNOWN_LAMBDA) where not known).
///
/// # Errors
/// [`CheckpointError::Tensor`] when `states` is not a whole number of rows or `lambdas` is not
/// one per row.
pub fn encode_states(states: &[f32], lambdas: &[f32], obs_dim: usize) -> Result<Vec<u8>, CheckpointError> {
    let bad = |reason: String| CheckpointError::Tensor { name: "states".into(), reason };
    if obs_dim == 0 || !states.len().is_multiple_of(obs_dim) {
        return Err(bad(format!("{} values are not rows of {obs_dim}", states.len())));
    }
    let rows = states.len() / obs_dim;
    if lambdas.len() != rows {
        return Err(bad(format!("{} λ values for {rows} states", lambdas.len())));
    }
    let (state_bytes, lambda_bytes) = (f32_bytes(states), f32_bytes(lambdas));
    let states = TensorView::new(Dtype::F32, vec![rows, obs_dim], &state_bytes).map_err(|e| bad(e.to_string()))?;
    let lambda = TensorView::new(Dtype::F32, vec![rows], &lambda_bytes).map_err(|e| bad(e.to_string()))?;
    safetensors::serialize([("states", states), ("lambda", lambda)], None).map_err(|e| bad(e.to_string()))
}

/// The [`STATES_FILE`] every checkpoint carries: [`STATE_SAMPLE`] states (fewer while the
/// buffer holds fewer) evenly spaced over `replay`, with their acting λ, encoded by
/// [`encode_states`].
///
/// # Errors
/// As [`encode_states`].
pub fn states_file(replay: &crate::replay::Replay) -> Result<Vec<u8>, CheckpointError> {
    let (states, lambdas) = replay.state_sample(STATE_SAMPLE);
    encode_states(&states, &lambdas, replay.obs_dim())
}

/// A checkpoint's state sample ([`STATES_FILE`]).
#[derive(Clone, Debug, PartialEq)]
pub struct StateSample {
    /// `rows × obs_dim` states, flat.
    pub states: Vec<f32>,
    /// Rows.
    pub rows: usize,
    /// The λ each state was acted with, when the file has them (older checkpoints do not) and
    /// any is known.
    pub lambdas: Option<Vec<f32>>,
}

/// The state sample stored in checkpoint `dir` ([`STATES_FILE`]), checked for shape and
/// finiteness.
///
/// # Errors
/// [`CheckpointError::Missing`] without the file (a checkpoint written before the learner
/// stored samples), [`CheckpointError::Weights`] for a file that is not safetensors,
/// [`CheckpointError::Tensor`] for a wrong shape, dtype or value.
pub fn load_states(dir: &Path, obs_dim: usize) -> Result<StateSample, CheckpointError> {
    let path = dir.join(STATES_FILE);
    if !path.is_file() {
        return Err(CheckpointError::Missing(path));
    }
    let bytes = fs::read(&path).map_err(io(&path))?;
    let file = SafeTensors::deserialize(&bytes)
        .map_err(|e| CheckpointError::Weights { path: path.clone(), reason: e.to_string() })?;
    let bad = |name: &str, reason: String| CheckpointError::Tensor { name: name.into(), reason };
    let floats = |data: &[u8]| -> Vec<f32> {
        data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
    };
    let view = file.tensor("states").map_err(|_| bad("states", "missing".into()))?;
    let shape = view.shape().to_vec();
    if view.dtype() != Dtype::F32 || shape.len() != 2 || shape[1] != obs_dim || shape[0] == 0 {
        return Err(bad("states", format!("{:?} {shape:?}, expected F32 [n ≥ 1, {obs_dim}]", view.dtype())));
    }
    let states = floats(view.data());
    if states.iter().any(|v| !v.is_finite()) {
        return Err(bad("states", "holds a non-finite value".into()));
    }
    let rows = shape[0];
    let lambdas = match file.tensor("lambda") {
        Err(_) => None,
        Ok(view) => {
            if view.dtype() != Dtype::F32 || view.shape() != [rows] {
                return Err(bad("lambda", format!("{:?} {:?}, expected F32 [{rows}]", view.dtype(), view.shape())));
            }
            let lambdas = floats(view.data());
            if lambdas.iter().any(|v| !v.is_finite()) {
                return Err(bad("lambda", "holds a non-finite value".into()));
            }
            lambdas.iter().any(|&l| l >= 0.0).then_some(lambdas)
        }
    };
    Ok(StateSample { states, rows, lambdas })
}

/// The task a checkpoint's networks were trained in, a JSON [`TaskRecord`] the learner writes
/// beside the weights: tasks of one observation width (PointGoal1 and CarGoal1, say) take each
/// other's networks without a dimension error, so evaluation and resumption check it.
pub const TASK_FILE: &str = "task.json";

/// What [`TASK_FILE`] holds.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskRecord {
    /// Registry name (`PointGoal1`, …).
    pub task: String,
    /// Hazards of the training layout (`None`: the task's default).
    pub hazards: Option<usize>,
    /// Episode length.
    pub horizon: u32,
}

impl TaskRecord {
    /// The file's bytes.
    pub fn to_json(&self) -> Vec<u8> {
        serde_json::to_vec_pretty(self).unwrap_or_default()
    }
}

/// The task checkpoint `dir` was trained in; `None` for one without [`TASK_FILE`] (written
/// before it existed, or by a tool).
///
/// # Errors
/// [`CheckpointError::Io`] for an unreadable file, [`CheckpointError::Manifest`] for one that
/// does not parse.
pub fn read_task(dir: &Path) -> Result<Option<TaskRecord>, CheckpointError> {
    let path = dir.join(TASK_FILE);
    let bytes = match fs::read(&path) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(source) => return Err(CheckpointError::Io { path, source }),
    };
    serde_json::from_slice(&bytes).map(Some).map_err(|e| CheckpointError::Manifest { path, reason: e.to_string() })
}

/// Refuses checkpoint `dir` for `task` when it records another task (other layouts of the same
/// task are fine: the adaptation experiment evaluates on them).
///
/// # Errors
/// [`CheckpointError::Incompatible`] naming both tasks; as [`read_task`].
pub fn check_task(dir: &Path, task: &str) -> Result<(), CheckpointError> {
    match read_task(dir)? {
        Some(record) if record.task != task => Err(CheckpointError::Incompatible(format!(
            "trained in {}, not {task} (pass --task {} to act in its own task)",
            record.task, record.task
        ))),
        _ => Ok(()),
    }
}

/// Refuses a checkpoint whose dimensions or network shapes differ from this run's, saying
/// what differs.
///
/// # Errors
/// [`CheckpointError::Incompatible`].
pub fn check_compatible(
    manifest: &Manifest,
    config: &DvacConfig,
    obs_dim: usize,
    act_dim: usize,
) -> Result<(), CheckpointError> {
    let mut diffs = Vec::new();
    if manifest.obs_dim != obs_dim {
        diffs.push(format!("obs_dim {} in the checkpoint, {obs_dim} here", manifest.obs_dim));
    }
    if manifest.act_dim != act_dim {
        diffs.push(format!("act_dim {} in the checkpoint, {act_dim} here", manifest.act_dim));
    }
    if manifest.config.algorithm != config.algorithm {
        let (theirs, ours) = (manifest.config.algorithm.name(), config.algorithm.name());
        diffs.push(format!("algorithm {theirs} in the checkpoint, {ours} here"));
    }
    let (theirs, ours) = (manifest.config.policy_hidden(), config.policy_hidden());
    if theirs != ours {
        diffs.push(format!("hidden {theirs:?} in the checkpoint, {ours:?} here"));
    }
    if manifest.config.lambda_prior != config.lambda_prior {
        diffs.push(format!(
            "lambda_prior {:?} in the checkpoint, {:?} here",
            manifest.config.lambda_prior, config.lambda_prior
        ));
    }
    if diffs.is_empty() { Ok(()) } else { Err(CheckpointError::Incompatible(diffs.join("; "))) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_task_record_refuses_another_task_and_allows_another_layout() {
        let dir = tempfile::tempdir().expect("tempdir");
        assert_eq!(read_task(dir.path()).expect("no file"), None);
        check_task(dir.path(), "CarGoal1").expect("without a record anything goes");
        let record = TaskRecord { task: "PointGoal1".into(), hazards: Some(8), horizon: 1000 };
        fs::write(dir.path().join(TASK_FILE), record.to_json()).expect("write");
        assert_eq!(read_task(dir.path()).expect("read"), Some(record));
        check_task(dir.path(), "PointGoal1").expect("its own task, whatever the hazards");
        let err = check_task(dir.path(), "CarGoal1").expect_err("another task").to_string();
        assert!(err.contains("trained in PointGoal1, not CarGoal1"), "{err}");
        fs::write(dir.path().join(TASK_FILE), b"{\"task\": 3}").expect("write");
        assert!(matches!(read_task(dir.path()), Err(CheckpointError::Manifest { .. })));
    }
}
