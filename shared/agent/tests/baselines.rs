//! Known-answer tests of the `sac-lag` and `sac-pid` baselines on the quadratic-cost bandit:
//! reward `a`, cost `a²`, one step per episode, so the λ-optimal action is
//! `clip((1−w)/(2w), −1, 1)` with `w = λ/(1+λ)` and a budget `d` on the episode cost is met
//! exactly at `a = √d`.
#![allow(missing_docs)]

use std::collections::BTreeMap;

use dvac_agent::checkpoint;
use dvac_agent::serial::SerialTrainer;
use dvac_agent::{ActMode, Algorithm, AlphaMode, Dvac, DvacConfig, LambdaPrior, Multiplier, PidConfig, w_of_lambda};
use dvac_core::analytic::QuadraticCostBandit;
use dvac_core::{Env, VecEnv};

fn bandit_config(algorithm: Algorithm, lambda_prior: LambdaPrior) -> DvacConfig {
    DvacConfig {
        algorithm,
        hidden: vec![32, 32],
        batch_size: 128,
        actor_lr: 1e-3,
        critic_lr: 1e-3,
        alpha_mode: AlphaMode::Fixed,
        alpha_init: 0.005,
        warmup_steps: 512,
        updates_per_env_step: 0.5,
        replay_capacity: 20_000,
        lambda_prior,
        seed: 5,
        ..DvacConfig::default()
    }
}

/// Trains on 8 bandits for `steps` env steps; returns the agent and the cost of every episode
/// in order.
fn train(config: DvacConfig, steps: u64) -> (Dvac, Vec<f64>) {
    let agent = Dvac::new(config, 1, 1).expect("agent");
    let envs: Vec<Box<dyn Env>> = (0..8).map(|_| Box::new(QuadraticCostBandit::new()) as Box<dyn Env>).collect();
    let mut trainer = SerialTrainer::new(agent, VecEnv::new(envs, 5).expect("vec env")).expect("trainer");
    let mut costs = Vec::new();
    trainer.run(steps, |e| costs.push(e.summary.cost_sum)).expect("training");
    (trainer.into_agent(), costs)
}

fn deterministic_action(agent: &Dvac, w: f32) -> f64 {
    let a = agent.act(&[0.0], &[w], ActMode::Deterministic, &mut rand::rng()).expect("act");
    f64::from(a[0])
}

#[test]
fn sac_lag_learns_the_optimal_action_of_its_fixed_lambda() {
    for (lambda, expected) in [(1.0, 0.5), (3.0, 1.0 / 6.0)] {
        let config = bandit_config(Algorithm::SacLag, LambdaPrior::Fixed { lambda });
        let (agent, _) = train(config, 6_000);
        assert_eq!(agent.lambda(), Some(lambda), "sac-lag holds its λ");
        let a = deterministic_action(&agent, w_of_lambda(lambda) as f32);
        assert!((a - expected).abs() < 0.1, "λ {lambda}: action {a}, λ-optimal {expected}");
    }
}

#[test]
fn sac_pid_drives_lambda_until_the_episode_cost_meets_the_budget() {
    // d = 0.09: met at a = 0.3, i.e. (1−w)/(2w) = 0.3, w = 1/1.6, λ* = 5/3.
    let budget = 0.09;
    let pid = PidConfig { kp: 1.0, ki: 0.02, kd: 0.0, lambda_max: Some(20.0), ..PidConfig::default() };
    let config = DvacConfig {
        cost_budget: budget,
        pid,
        ..bandit_config(Algorithm::SacPid, LambdaPrior::UniformW { lambda_max: 20.0 })
    };
    let (agent, costs) = train(config, 12_000);
    let lambda = agent.lambda().expect("sac-pid has a λ");
    assert!(costs[..64].iter().sum::<f64>() / 64.0 > 3.0 * budget, "starting at λ = 0, cost is over budget");
    let tail = &costs[costs.len() - 2_000..];
    let mean = tail.iter().sum::<f64>() / tail.len() as f64;
    assert!((mean - budget).abs() < 0.35 * budget, "last episodes' mean cost {mean}, budget {budget}");
    assert!((0.8..3.5).contains(&lambda), "controller's λ {lambda}, λ* = 5/3");
    let Some(Multiplier::Pid(pid)) = agent.multiplier() else { panic!("sac-pid runs the PID controller") };
    assert_eq!(pid.updates() as usize, costs.len(), "every episode's cost reached the controller");
}

#[test]
fn baseline_checkpoints_keep_lambda_and_controller_state() {
    let dir = tempfile::tempdir().expect("tmp");
    let config = DvacConfig { cost_budget: 0.2, ..bandit_config(Algorithm::SacPid, LambdaPrior::default()) };
    let (agent, _) = train(DvacConfig { warmup_steps: 64, ..config }, 400);
    let path = checkpoint::save(&agent, dir.path(), &BTreeMap::new(), 2).expect("save");
    let (mut loaded, manifest) = checkpoint::load(&path).expect("load");
    assert_eq!(manifest.config.algorithm, Algorithm::SacPid);
    assert_eq!(loaded.multiplier(), agent.multiplier(), "λ, integral and EMAs come back");
    // The resumed controller goes on from the same state.
    let mut original = agent;
    assert_eq!(loaded.observe_episode(0.0, 1.0).expect("cost"), original.observe_episode(0.0, 1.0).expect("cost"));

    // A DVAC checkpoint has no multiplier; a baseline's manifest without one is refused.
    let manifest_path = path.join(checkpoint::MANIFEST_FILE);
    let mut json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&manifest_path).expect("read")).expect("json");
    json.as_object_mut().expect("object").remove("multiplier");
    std::fs::write(&manifest_path, serde_json::to_vec(&json).expect("encode")).expect("write");
    let err = checkpoint::load(&path).map(|_| ()).expect_err("multiplier missing");
    assert!(err.to_string().contains("sac-pid needs a λ multiplier"), "{err}");
}

#[test]
fn configs_name_the_baseline_keys_at_fault() {
    let err = DvacConfig::from_toml("algorithm = \"sac-lag\"\n").expect_err("sac-lag without a fixed λ");
    assert!(err.to_string().contains("lambda_prior") && err.to_string().contains("fixed"), "{err}");
    let err = DvacConfig::from_toml("algorithm = \"sac-pid\"\ncost_budget = -1.0\n").expect_err("budget");
    assert!(err.to_string().contains("cost_budget"), "{err}");
    let err = DvacConfig::from_toml("algorithm = \"sac-pid\"\n[pid]\nki = -0.1\n").expect_err("gain");
    assert!(err.to_string().contains("pid.ki"), "{err}");
    let err = DvacConfig::from_toml("algorithm = \"ppo\"\n").expect_err("unknown algorithm");
    assert!(err.to_string().contains("ppo"), "{err}");
    let config =
        DvacConfig::from_toml("algorithm = \"sac-pid\"\ncost_budget = 10.0\n[pid]\nkp = 0.2\nlambda_init = 0.5\n")
            .expect("valid sac-pid");
    assert_eq!((config.algorithm, config.cost_budget, config.pid.kp), (Algorithm::SacPid, 10.0, 0.2));
    assert_eq!(Dvac::new(config, 3, 2).expect("agent").lambda(), Some(0.5), "λ starts at lambda_init");
    let fixed = DvacConfig::from_toml("algorithm = \"sac-lag\"\n[lambda_prior]\nkind = \"fixed\"\nlambda = 0.6\n")
        .expect("valid sac-lag");
    assert_eq!(Dvac::new(fixed, 3, 2).expect("agent").lambda(), Some(0.6));
    assert_eq!(Dvac::new(DvacConfig::default(), 3, 2).expect("agent").lambda(), None, "DVAC has no single λ");
}
