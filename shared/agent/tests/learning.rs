//! Known-answer tests of the DVAC update and the serial trainer.
#![allow(missing_docs, clippy::needless_range_loop)]

use dvac_agent::serial::SerialTrainer;
use dvac_agent::{
    AlphaMode, Batch, CostPairTarget, CriticForm, Dvac, DvacConfig, LambdaPrior, Replay, Targets, Transition,
};
use dvac_core::analytic::QuadraticCostBandit;
use dvac_core::{Env, VecEnv};
use rand::{Rng, SeedableRng};

fn tiny(alpha: f64) -> DvacConfig {
    DvacConfig {
        hidden: vec![3],
        batch_size: 2,
        replay_capacity: 16,
        alpha_init: alpha,
        alpha_mode: AlphaMode::Fixed,
        ..DvacConfig::default()
    }
}

fn tiny_batch() -> Batch {
    Batch {
        obs: vec![0.1, -0.2, 0.3, 0.4],
        action: vec![0.5, -0.6],
        reward: vec![1.0, -0.5],
        cost: vec![0.2, 0.9],
        next_obs: vec![0.15, -0.1, 0.35, 0.45],
        terminated: vec![0.0, 1.0],
        lambda: Vec::new(),
    }
}

/// Reads a named tensor as a flat f64 vector.
fn tensor(agent: &Dvac, name: &str) -> Vec<f64> {
    let (_, t) = agent.named_tensors().into_iter().find(|(n, _)| n == name).expect("tensor exists");
    t.flatten_all().expect("flat").to_vec1::<f32>().expect("f32").into_iter().map(f64::from).collect()
}

/// Target critic `member` at input `x` (one hidden layer of 3, ReLU), by hand.
fn target_q(agent: &Dvac, member: usize, x: &[f64]) -> f64 {
    let (w0, b0, w1, b1) = (
        tensor(agent, "critic_target.w0"),
        tensor(agent, "critic_target.b0"),
        tensor(agent, "critic_target.w1"),
        tensor(agent, "critic_target.b1"),
    );
    let (inp, hid) = (x.len(), 3);
    let mut out = b1[member];
    for j in 0..hid {
        let mut z = b0[member * hid + j];
        for (i, xi) in x.iter().enumerate() {
            z += xi * w0[member * inp * hid + i * hid + j];
        }
        out += z.max(0.0) * w1[member * hid + j];
    }
    out
}

#[test]
fn bellman_targets_match_a_hand_computation() {
    let gamma = 0.99;
    let w = [0.25f32, 0.75];
    for alpha in [0.2, 0.7] {
        let agent = Dvac::new(tiny(alpha), 2, 1).expect("agent");
        let batch = tiny_batch();
        let inputs = agent.inputs(&batch, &w, vec![0.3, -1.1], vec![0.8, -0.4]).expect("inputs");
        let t = agent.targets(&inputs).expect("targets");
        for row in 0..2 {
            let wf = f64::from(w[row]);
            let (r, c) = (f64::from(batch.reward[row]), f64::from(batch.cost[row]));
            let not_done = 1.0 - f64::from(batch.terminated[row]);
            let x = [
                f64::from(batch.next_obs[2 * row]),
                f64::from(batch.next_obs[2 * row + 1]),
                f64::from(t.next_action[row]),
                wf,
            ];
            let (q1, q2, qc) = (target_q(&agent, 0, &x), target_q(&agent, 1, &x), target_q(&agent, 2, &x));
            let r_hat = (1.0 - wf) * r - wf * c;
            let q_hat = r_hat + gamma * not_done * (q1.min(q2) - alpha * f64::from(t.next_log_prob[row]));
            // Costs are non-negative: so is the cost target.
            let qc_hat = (c + gamma * not_done * qc).max(0.0);
            assert!((f64::from(t.q[row]) - q_hat).abs() < 1e-5, "row {row} α {alpha}: Q̂ {} vs {q_hat}", t.q[row]);
            assert!((f64::from(t.qc[row]) - qc_hat).abs() < 1e-5, "row {row}: Q̂c {} vs {qc_hat}", t.qc[row]);
        }
        // The terminal row does not bootstrap at all.
        let r_hat = (1.0 - 0.75) * -0.5 - 0.75 * 0.9;
        assert!((f64::from(t.q[1]) - r_hat).abs() < 1e-6);
        assert!((f64::from(t.qc[1]) - 0.9).abs() < 1e-6);
    }
    // α moves the reward target but never the cost target (no entropy term in Q̂c).
    let targets = |alpha: f64| {
        let agent = Dvac::new(tiny(alpha), 2, 1).expect("agent");
        let inputs = agent.inputs(&tiny_batch(), &w, vec![0.3, -1.1], vec![0.8, -0.4]).expect("inputs");
        agent.targets(&inputs).expect("targets")
    };
    let (low, high) = (targets(0.1), targets(5.0));
    assert_eq!(low.qc, high.qc);
    assert_ne!(low.q[0], high.q[0]);
}

/// A pair of cost critics on `cost_pair_target`, its Bellman targets for the tiny batch, and
/// its two target members' values at row 0's `[s′, a′, w]` (checked to differ).
fn pair_targets(cost_pair_target: CostPairTarget) -> (Dvac, Targets, [f64; 2]) {
    let w = [0.25f32, 0.75];
    let config = DvacConfig { cost_critics: 2, cost_pair_target, ..tiny(0.2) };
    let agent = Dvac::new(config, 2, 1).expect("agent");
    let batch = tiny_batch();
    let inputs = agent.inputs(&batch, &w, vec![0.3, -1.1], vec![0.8, -0.4]).expect("inputs");
    let t = agent.targets(&inputs).expect("targets");
    assert_eq!(t.all.dims(), &[4, 2, 1], "a target for each twin and each member of the pair");
    let x = [f64::from(batch.next_obs[0]), f64::from(batch.next_obs[1]), f64::from(t.next_action[0]), f64::from(w[0])];
    let (first, second) = (target_q(&agent, 2, &x), target_q(&agent, 3, &x));
    assert!((first - second).abs() > 1e-4, "the pair starts apart: {first} vs {second}");
    (agent, t, [first, second])
}

#[test]
fn a_pessimistic_pair_s_cost_target_takes_the_larger_member() {
    let gamma = 0.99;
    let (agent, t, [first, second]) = pair_targets(CostPairTarget::Max);
    let row = 0;
    let c = f64::from(tiny_batch().cost[row]);
    let qc_hat = (c + gamma * first.max(second)).max(0.0);
    assert!((f64::from(t.qc[row]) - qc_hat).abs() < 1e-5, "Q̂c {} vs {qc_hat}", t.qc[row]);
    // The terminal row does not bootstrap, so both members agree on it.
    assert!((f64::from(t.qc[1]) - 0.9).abs() < 1e-6);
    assert_eq!(agent.critic_values(&[0.1, -0.2, 0.5, 0.25]).expect("members").len(), 4);
}

#[test]
fn a_pair_on_its_own_targets_bootstraps_each_member_on_its_own_target_member() {
    let gamma = 0.99;
    let (_, t, members) = pair_targets(CostPairTarget::Own);
    assert_eq!(t.qc.len(), 4, "one target per member and row");
    let row = 0;
    let c = f64::from(tiny_batch().cost[row]);
    for (member, q) in members.into_iter().enumerate() {
        let own = (c + gamma * q).max(0.0);
        let got = f64::from(t.qc[member * 2 + row]);
        assert!((got - own).abs() < 1e-5, "member {member}: Q̂c {got} vs its own {own}");
    }
    let all = t.all.flatten_all().expect("flat").to_vec1::<f32>().expect("targets");
    assert_eq!(&all[4..], &t.qc[..], "the stacked targets carry each member's own");
    // The terminal row does not bootstrap, so both members agree on it.
    assert!((f64::from(t.qc[1]) - 0.9).abs() < 1e-6 && (f64::from(t.qc[3]) - 0.9).abs() < 1e-6);
}

#[test]
fn the_conservative_term_raises_q_c_on_policy_actions_and_lowers_it_on_replay_actions() {
    let config = DvacConfig { hidden: vec![16], critic_lr: 1e-2, conservative_weight: 1.0, ..tiny(0.1) };
    let mut agent = Dvac::new(config, 2, 1).expect("agent");
    let mut batch = tiny_batch();
    batch.action = vec![-0.9, -0.9];
    let w = [0.5f32, 0.5];
    let eps = vec![0.2f32, -0.3];
    let inputs = agent.inputs(&batch, &w, eps.clone(), vec![0.0, 0.0]).expect("inputs");
    let x_pi: Vec<f32> = vec![batch.obs[0], batch.obs[1], w[0], batch.obs[2], batch.obs[3], w[1]];
    let q_c = |agent: &Dvac| -> (f64, f64) {
        let (pi, _) = agent.policy_actions(&x_pi, &eps).expect("policy");
        let rows = |actions: &[f32]| -> Vec<f32> {
            (0..2).flat_map(|r| [batch.obs[2 * r], batch.obs[2 * r + 1], actions[r], w[r]]).collect()
        };
        let mean = |v: &[f32]| v.iter().map(|&x| f64::from(x)).sum::<f64>() / v.len() as f64;
        (
            mean(&agent.critic_values(&rows(&pi)).expect("q")[2]),
            mean(&agent.critic_values(&rows(&batch.action)).expect("q")[2]),
        )
    };
    let (policy_before, replay_before) = q_c(&agent);
    for _ in 0..40 {
        agent.conservative_step(&inputs).expect("step");
    }
    let (policy_after, replay_after) = q_c(&agent);
    assert!(policy_after > policy_before + 0.02, "Q_c on policy actions {policy_before} -> {policy_after}");
    assert!(replay_after < replay_before - 0.02, "Q_c on replay actions {replay_before} -> {replay_after}");
}

fn filled_replay(seed: u64) -> Replay {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut replay = Replay::new(3, 2, 512);
    for _ in 0..512 {
        let obs: [f32; 3] = [rng.random(), rng.random(), rng.random()];
        let next: [f32; 3] = [rng.random(), rng.random(), rng.random()];
        let action: [f32; 2] = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
        let t = Transition {
            obs: &obs,
            action: &action,
            reward: rng.random(),
            cost: rng.random(),
            next_obs: &next,
            terminated: rng.random_bool(0.1),
            truncated: false,
            lambda: 0.0,
        };
        replay.insert(&t).expect("valid");
    }
    replay
}

#[test]
fn one_seed_gives_identical_weights_after_updates() {
    let config =
        |seed| DvacConfig { hidden: vec![32, 32], batch_size: 64, replay_capacity: 512, seed, ..DvacConfig::default() };
    let run = |seed: u64, threads: usize, updates: usize| {
        let mut agent = Dvac::new(config(seed), 3, 2).expect("agent");
        agent.set_threads(threads).expect("threads");
        let replay = filled_replay(1);
        for _ in 0..updates {
            agent.update(&replay).expect("update");
        }
        agent
            .named_tensors()
            .into_iter()
            .map(|(n, t)| (n, t.flatten_all().expect("f").to_vec1::<f32>().expect("v")))
            .collect::<Vec<_>>()
    };
    for threads in [1, 2, 3] {
        let a = run(3, threads, 25);
        assert_eq!(a, run(3, threads, 25), "same seed, {threads} threads: bit-identical weights");
        assert_ne!(a, run(4, threads, 25), "another seed, other weights");
    }
    // Thread counts differ only by the order sums are taken in: after one update the weights
    // agree to float rounding (Adam's first step moves each by about the learning rate, so a
    // wrong reduction would show at that scale).
    let one = run(3, 1, 1);
    for threads in [2, 3] {
        for ((name, a), (_, b)) in one.iter().zip(&run(3, threads, 1)) {
            let worst = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
            assert!(worst < 1e-6, "{name} at {threads} threads differs by {worst}");
        }
    }
}

#[test]
fn update_figures_are_finite_and_alpha_tunes_toward_the_entropy_target() {
    let config = DvacConfig {
        hidden: vec![32, 32],
        batch_size: 64,
        replay_capacity: 512,
        alpha_lr: 1e-2,
        ..DvacConfig::default()
    };
    let mut agent = Dvac::new(config, 3, 2).expect("agent");
    let replay = filled_replay(2);
    let mut stats = agent.update(&replay).expect("update");
    for _ in 0..50 {
        stats = agent.update(&replay).expect("update");
    }
    for v in [
        stats.critic_loss,
        stats.cost_critic_loss,
        stats.conservative,
        stats.actor_loss,
        stats.entropy,
        stats.q_mean,
        stats.qc_mean,
    ] {
        assert!(v.is_finite(), "{stats:?}");
    }
    // A fresh policy's entropy is far above the target −|A| = −2, so α falls from 1.
    assert!(stats.alpha < 0.9, "α {}", stats.alpha);
    assert_eq!(agent.updates(), 51);
    let small = Replay::new(3, 2, 512);
    assert!(agent.update(&small).is_err(), "no update from an empty replay");
}

#[test]
fn the_universal_policy_learns_the_lambda_optimal_actions_of_the_bandit() {
    learns_the_bandit_s_lambda_optimal_actions(CriticForm::Lagrangian);
}

#[test]
fn the_decomposed_critic_learns_the_same_lambda_optimal_actions() {
    // Eq. 23 as the parameterisation reaches the same λ-optimal policies (Proposition 3).
    learns_the_bandit_s_lambda_optimal_actions(CriticForm::Decomposed);
}

fn learns_the_bandit_s_lambda_optimal_actions(critic: CriticForm) {
    let config = DvacConfig {
        critic,
        hidden: vec![64, 64],
        batch_size: 128,
        actor_lr: 1e-3,
        critic_lr: 1e-3,
        alpha_mode: AlphaMode::Fixed,
        alpha_init: 0.005,
        warmup_steps: 512,
        updates_per_env_step: 0.5,
        replay_capacity: 20_000,
        lambda_prior: LambdaPrior::UniformW { lambda_max: 20.0 },
        seed: 11,
        ..DvacConfig::default()
    };
    let agent = Dvac::new(config, 1, 1).expect("agent");
    let envs: Vec<Box<dyn Env>> = (0..8).map(|_| Box::new(QuadraticCostBandit::new()) as Box<dyn Env>).collect();
    let mut trainer = SerialTrainer::new(agent, VecEnv::new(envs, 5).expect("vec env")).expect("trainer");
    trainer.run(8_000, |_| {}).expect("training");
    let agent = trainer.into_agent();

    let grid = [0.1f32, 0.3, 0.5, 0.67, 0.8, 0.9];
    let actions =
        agent.act(&vec![0.0; grid.len()], &grid, dvac_agent::ActMode::Deterministic, &mut rand::rng()).expect("act");
    for (&w, &a) in grid.iter().zip(&actions) {
        if [0.5, 0.67, 0.8].contains(&w) {
            let best = QuadraticCostBandit::optimal_action(f64::from(w));
            assert!((f64::from(a) - best).abs() < 0.1, "{critic:?}, w {w}: action {a}, λ-optimal {best}");
        }
    }
    // Corollary 4.1: the cost a² of the λ-optimal policy falls as λ rises.
    for pair in actions.windows(2) {
        assert!(pair[1] * pair[1] <= pair[0] * pair[0] + 1e-3, "costs along the grid: {actions:?}");
    }
    assert!(actions[0] * actions[0] > 4.0 * actions[5] * actions[5], "the policy really depends on λ: {actions:?}");
}

mod checkpoints {
    use super::*;
    use dvac_agent::checkpoint::{self, CheckpointError, Extra};
    use std::collections::BTreeMap;

    fn trained(seed: u64) -> (Dvac, Replay) {
        let config =
            DvacConfig { hidden: vec![16, 16], batch_size: 32, replay_capacity: 512, seed, ..DvacConfig::default() };
        let mut agent = Dvac::new(config, 3, 2).expect("agent");
        let replay = filled_replay(seed);
        for _ in 0..5 {
            agent.update(&replay).expect("update");
        }
        (agent, replay)
    }

    fn bits(agent: &Dvac) -> Vec<(String, Vec<u32>)> {
        agent
            .named_tensors()
            .into_iter()
            .map(|(n, t)| {
                (n, t.flatten_all().expect("f").to_vec1::<f32>().expect("v").iter().map(|x| x.to_bits()).collect())
            })
            .collect()
    }

    #[test]
    fn round_trip_is_bit_exact_and_resumes_the_same_run() {
        for threads in [1, 2] {
            round_trip_at(threads);
        }
    }

    fn round_trip_at(threads: usize) {
        let dir = tempfile::tempdir().expect("tmp");
        let (mut agent, replay) = trained(1);
        agent.set_threads(threads).expect("threads");
        let counters = BTreeMap::from([("env_steps".to_string(), 1234u64)]);
        let path = checkpoint::save(&agent, dir.path(), &counters, 3).expect("save");
        assert_eq!(checkpoint::latest(dir.path()).expect("latest"), Some(path.clone()));
        assert!(path.join(checkpoint::CONFIG_FILE).is_file(), "the config is saved beside the weights");

        let (mut loaded, manifest) = checkpoint::load(&path).expect("load");
        assert_eq!(loaded.threads(), 1, "the thread count is the process's, not the checkpoint's");
        loaded.set_threads(threads).expect("threads");
        assert_eq!(bits(&loaded), bits(&agent));
        assert_eq!(manifest.counters, counters);
        assert_eq!((loaded.updates(), loaded.alpha()), (agent.updates(), agent.alpha()));
        // Moments, α's optimiser and the RNG came back too: both continue identically.
        for _ in 0..3 {
            agent.update(&replay).expect("update");
            loaded.update(&replay).expect("update");
        }
        assert_eq!(bits(&loaded), bits(&agent));
    }

    #[test]
    fn a_pessimistic_pair_round_trips_and_its_cost_model_reads_the_larger_member() {
        let dir = tempfile::tempdir().expect("tmp");
        let config = DvacConfig {
            hidden: vec![16, 16],
            batch_size: 32,
            replay_capacity: 512,
            cost_critics: 2,
            seed: 4,
            ..DvacConfig::default()
        };
        let mut agent = Dvac::new(config, 3, 2).expect("agent");
        let replay = filled_replay(4);
        for _ in 0..5 {
            agent.update(&replay).expect("update");
        }
        let path = checkpoint::save(&agent, dir.path(), &BTreeMap::new(), 3).expect("save");
        let (mut loaded, _) = checkpoint::load(&path).expect("load");
        assert_eq!(bits(&loaded), bits(&agent));
        agent.update(&replay).expect("update");
        loaded.update(&replay).expect("update");
        assert_eq!(bits(&loaded), bits(&agent), "the pair resumes the same run");

        let (model, _) = checkpoint::load_cost_model(&path).expect("cost model");
        let x_q: Vec<f32> = (0..4 * 6).map(|i| (i as f32 * 0.37).sin()).collect();
        let (before, _) = checkpoint::load(&path).expect("load");
        let members = before.critic_values(&x_q).expect("members");
        let read = model.cost_values(&x_q).expect("Q_c");
        let twins = model.twin_values(&x_q).expect("twins");
        assert_eq!((read.len(), twins.len()), (4, 4));
        for r in 0..4 {
            assert_eq!(read[r], members[2][r].max(members[3][r]), "row {r}");
            assert_eq!(twins[r], members[0][r].min(members[1][r]), "row {r}: the smaller twin");
        }
        assert!((0..4).any(|r| members[2][r] != members[3][r]), "the members differ");
        assert!((0..4).any(|r| members[0][r] != members[1][r]), "the twins differ");
        // The learner's own snapshot (the in-training search's) reads the same values.
        let snapshot = before.cost_model().expect("snapshot");
        assert_eq!(snapshot.cost_values(&x_q).expect("Q_c"), read);
        assert_eq!(snapshot.twin_values(&x_q).expect("twins"), twins);

        // One member's checkpoint does not load as a pair: the critic's shape is named.
        let single = DvacConfig { cost_critics: 1, ..loaded.config().clone() };
        let manifest_path = path.join(checkpoint::MANIFEST_FILE);
        let text = std::fs::read_to_string(&manifest_path).expect("manifest");
        let mut value: serde_json::Value = serde_json::from_str(&text).expect("json");
        value["config"]["cost_critics"] = serde_json::json!(single.cost_critics);
        std::fs::write(&manifest_path, value.to_string()).expect("write");
        let err = checkpoint::load(&path).map(|_| ()).expect_err("shape mismatch");
        assert!(err.to_string().contains("critic.w0") && err.to_string().contains("shape"), "{err}");
    }

    #[test]
    fn corrupt_truncated_and_mismatched_checkpoints_are_refused_with_reasons() {
        let dir = tempfile::tempdir().expect("tmp");
        let (agent, _) = trained(2);
        let path = checkpoint::save(&agent, dir.path(), &BTreeMap::new(), 3).expect("save");
        let weights = path.join(checkpoint::WEIGHTS_FILE);
        let original = std::fs::read(&weights).expect("read");

        // A flipped byte near the end (inside the last tensor's data) fails its checksum.
        let mut flipped = original.clone();
        let at = flipped.len() - 3;
        flipped[at] ^= 0x40;
        std::fs::write(&weights, &flipped).expect("write");
        let err = checkpoint::load(&path).map(|_| ()).expect_err("flipped byte");
        assert!(matches!(err, CheckpointError::Tensor { .. }) && err.to_string().contains("checksum"), "{err}");

        std::fs::write(&weights, &original[..original.len() / 2]).expect("truncate");
        let err = checkpoint::load(&path).map(|_| ()).expect_err("truncated");
        assert!(matches!(err, CheckpointError::Weights { .. }), "{err}");
        assert!(err.to_string().contains("corrupt"), "{err}");

        // A manifest claiming other widths than the stored tensors: the tensor is named.
        std::fs::write(&weights, &original).expect("restore");
        let manifest_path = path.join(checkpoint::MANIFEST_FILE);
        let text = std::fs::read_to_string(&manifest_path).expect("manifest");
        let mut value: serde_json::Value = serde_json::from_str(&text).expect("json");
        value["config"]["hidden"] = serde_json::json!([8, 16]);
        std::fs::write(&manifest_path, value.to_string()).expect("write");
        let err = checkpoint::load(&path).map(|_| ()).expect_err("shape mismatch");
        assert!(err.to_string().contains("tensor policy.w0") && err.to_string().contains("shape"), "{err}");

        value["config"]["hidden"] = serde_json::json!([16, 16]);
        value["format_version"] = serde_json::json!(99);
        std::fs::write(&manifest_path, value.to_string()).expect("write");
        let err = checkpoint::load(&path).map(|_| ()).expect_err("version");
        assert!(err.to_string().contains("format version Some(99)"), "{err}");

        // A valid checkpoint for another run says what differs.
        std::fs::write(&manifest_path, text).expect("restore");
        let (_, manifest) = checkpoint::load(&path).expect("intact again");
        let other = DvacConfig { hidden: vec![64, 64], ..manifest.config.clone() };
        let err = checkpoint::check_compatible(&manifest, &other, 3, 2).expect_err("other run");
        assert!(err.to_string().contains("hidden [16, 16] in the checkpoint, [64, 64] here"), "{err}");
        checkpoint::check_compatible(&manifest, &manifest.config, 3, 2).expect("same run");
    }

    #[test]
    fn an_unfinished_write_never_replaces_the_last_good_checkpoint() {
        let dir = tempfile::tempdir().expect("tmp");
        let (mut agent, replay) = trained(3);
        let first = checkpoint::save(&agent, dir.path(), &BTreeMap::new(), 2).expect("save");
        // A crash mid-write leaves only a hidden temporary directory behind.
        let stale = dir.path().join(".tmp-ckpt-000000000099-1");
        std::fs::create_dir(&stale).expect("stale");
        std::fs::write(stale.join(checkpoint::WEIGHTS_FILE), b"half a file").expect("partial");
        assert_eq!(checkpoint::latest(dir.path()).expect("latest"), Some(first.clone()));
        checkpoint::load(&first).expect("still loads");

        for _ in 0..3 {
            agent.update(&replay).expect("update");
            checkpoint::save(&agent, dir.path(), &BTreeMap::new(), 2).expect("save");
        }
        let kept = std::fs::read_dir(dir.path())
            .expect("dir")
            .filter_map(Result::ok)
            .filter(|e| e.file_name().to_string_lossy().starts_with("ckpt-"))
            .count();
        assert_eq!(kept, 2, "only the newest two are kept");
        assert!(!first.exists());
        let newest = checkpoint::latest(dir.path()).expect("latest").expect("some");
        assert_eq!(checkpoint::load(&newest).expect("load").0.updates(), agent.updates());
        assert!(!stale.exists(), "a dead writer's temporary directory is removed");
    }

    #[test]
    fn saving_twice_at_one_update_count_or_beside_a_newer_orphan_keeps_latest_loadable() {
        let dir = tempfile::tempdir().expect("tmp");
        let (mut agent, replay) = trained(5);
        // An orphan from a writer that crashed after its rename, before LATEST: newer by name.
        let orphan = dir.path().join("ckpt-999999999999");
        std::fs::create_dir(&orphan).expect("orphan");
        let first = checkpoint::save(&agent, dir.path(), &BTreeMap::new(), 1).expect("save");
        let again = checkpoint::save(&agent, dir.path(), &BTreeMap::new(), 1).expect("same update count");
        assert_ne!(first, again, "the checkpoint LATEST named is not overwritten in place");
        assert_eq!(checkpoint::latest(dir.path()).expect("latest"), Some(again.clone()));
        checkpoint::load(&again).expect("keep = 1 never prunes the checkpoint LATEST names");
        agent.update(&replay).expect("update");
        let extra = [(checkpoint::STATES_FILE, Extra::Bytes(&b"snapshot"[..]))];
        let third = checkpoint::save_with(&agent, dir.path(), &BTreeMap::new(), 1, &extra).expect("save");
        assert_eq!(std::fs::read(third.join(checkpoint::STATES_FILE)).expect("extra file"), b"snapshot");
        let bad = [("../x", Extra::Bytes(&b""[..]))];
        assert!(checkpoint::save_with(&agent, dir.path(), &BTreeMap::new(), 1, &bad).is_err());
        // The replay is staged beside the checkpoints straight from its ring and moved in.
        let staged = checkpoint::stage_replay(dir.path(), &replay).expect("stage");
        let staged_bytes = std::fs::read(&staged).expect("staged file");
        assert_eq!(staged_bytes, replay.to_safetensors().expect("encode"), "the file is the in-memory snapshot");
        let extra = [(checkpoint::REPLAY_FILE, Extra::Staged(&staged))];
        agent.update(&replay).expect("update");
        let fourth = checkpoint::save_with(&agent, dir.path(), &BTreeMap::new(), 1, &extra).expect("save");
        assert!(!staged.exists(), "moved, not copied");
        let stored = std::fs::read(fourth.join(checkpoint::REPLAY_FILE)).expect("replay file");
        let back =
            Replay::from_safetensors(&stored, replay.obs_dim(), replay.act_dim(), replay.capacity()).expect("decode");
        assert_eq!((back.len(), back.inserted()), (replay.len(), replay.inserted()));
        // A staged file a dead writer left (another process id) is pruned by the next save.
        let orphan = dir.path().join(".tmp-stage-replay.safetensors-1");
        std::fs::write(&orphan, b"half").expect("orphan");
        agent.update(&replay).expect("update");
        checkpoint::save(&agent, dir.path(), &BTreeMap::new(), 1).expect("save");
        assert!(!orphan.exists(), "a dead writer's staged file is removed");
        let missing = [(checkpoint::REPLAY_FILE, Extra::Staged(&staged))];
        assert!(checkpoint::save_with(&agent, dir.path(), &BTreeMap::new(), 1, &missing).is_err(), "nothing staged");
    }

    #[test]
    fn a_state_sample_round_trips_and_bad_ones_are_refused() {
        let dir = tempfile::tempdir().expect("tmp");
        let (agent, _) = trained(6);
        let states: Vec<f32> = (0..12).map(|v| v as f32 * 0.5).collect();
        let lambdas = [0.0, 0.5, dvac_agent::replay::UNKNOWN_LAMBDA, 2.0];
        let bytes = checkpoint::encode_states(&states, &lambdas, 3).expect("encode");
        let path = checkpoint::save_with(
            &agent,
            dir.path(),
            &BTreeMap::new(),
            2,
            &[(checkpoint::STATES_FILE, Extra::Bytes(&bytes))],
        )
        .expect("save");
        let loaded = checkpoint::load_states(&path, 3).expect("load");
        assert_eq!((loaded.states, loaded.rows, loaded.lambdas), (states.clone(), 4, Some(lambdas.to_vec())));
        let err = checkpoint::load_states(&path, 4).expect_err("other width");
        assert!(err.to_string().contains("[4, 3]"), "{err}");
        assert!(checkpoint::encode_states(&states[..11], &lambdas, 3).is_err(), "not whole rows");
        assert!(checkpoint::encode_states(&states, &lambdas[..3], 3).is_err(), "a λ per row");
        // A sample from before the λ column: states only, λ unknown.
        let raw: Vec<u8> = states.iter().flat_map(|v| v.to_le_bytes()).collect();
        let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![4, 3], &raw).expect("view");
        let old = safetensors::serialize([("states", view)], None).expect("encode");
        let old_path = checkpoint::save_with(
            &agent,
            &dir.path().join("old"),
            &BTreeMap::new(),
            2,
            &[(checkpoint::STATES_FILE, Extra::Bytes(&old))],
        )
        .expect("save");
        assert_eq!(checkpoint::load_states(&old_path, 3).expect("load").lambdas, None);
        let empty = checkpoint::save(&agent, &dir.path().join("other"), &BTreeMap::new(), 2).expect("save");
        assert!(matches!(checkpoint::load_states(&empty, 3), Err(CheckpointError::Missing(_))));
    }

    #[test]
    fn an_unwritable_directory_is_a_clear_error() {
        let dir = tempfile::tempdir().expect("tmp");
        let blocker = dir.path().join("file");
        std::fs::write(&blocker, b"x").expect("write");
        let (agent, _) = trained(4);
        let err = checkpoint::save(&agent, &blocker.join("sub"), &BTreeMap::new(), 2).expect_err("not a directory");
        assert!(matches!(err, CheckpointError::Io { .. }), "{err}");
        assert!(matches!(checkpoint::load(dir.path()), Err(CheckpointError::Missing(_))));
    }
}
