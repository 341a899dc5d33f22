//! A frozen policy on a real agent: updates step the critics alone, on one thread and split,
//! and thawing lets the policy learn again.
#![allow(missing_docs)]

use dvac_agent::{Dvac, DvacConfig, LambdaPrior, Replay, Transition};

fn replay() -> Replay {
    let mut replay = Replay::new(2, 1, 8);
    for i in 0..8 {
        let (obs, next) = ([i as f32 / 8.0, 0.5], [0.5, i as f32 / 8.0]);
        let t = Transition {
            obs: &obs,
            action: &[0.1 * i as f32 - 0.4],
            reward: 1.0 - i as f32 / 8.0,
            cost: i as f32 / 8.0,
            next_obs: &next,
            terminated: false,
            truncated: false,
            lambda: 0.2,
        };
        replay.insert(&t).expect("valid");
    }
    replay
}

/// The agent's parameters whose names start with `prefix`, flattened.
fn params(agent: &Dvac, prefix: &str) -> Vec<f32> {
    agent
        .named_tensors()
        .into_iter()
        .filter(|(name, _)| name.starts_with(prefix))
        .flat_map(|(_, t)| t.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("f32 tensor"))
        .collect()
}

#[test]
fn a_frozen_policy_keeps_its_weights_and_alpha_while_the_critics_learn() {
    let replay = replay();
    for threads in [1, 2] {
        let config = DvacConfig {
            hidden: vec![8],
            batch_size: 4,
            replay_capacity: 8,
            lambda_prior: LambdaPrior::UniformW { lambda_max: 0.3 },
            ..DvacConfig::default()
        };
        let mut agent = Dvac::new(config, 2, 1).expect("agent");
        agent.set_threads(threads).expect("threads");
        agent.update(&replay).expect("update");
        let (policy, critic, alpha) = (params(&agent, "policy."), params(&agent, "critic."), agent.alpha());

        agent.set_policy_frozen(true);
        assert!(agent.policy_frozen());
        for _ in 0..5 {
            let stats = agent.update(&replay).expect("update");
            assert!(stats.actor_loss.is_finite(), "the actor's loss is still reported: {stats:?}");
        }
        assert_eq!(agent.updates(), 6);
        assert_eq!(params(&agent, "policy."), policy, "{threads} thread(s): the policy did not move");
        assert_eq!(agent.alpha(), alpha, "nor α");
        assert_ne!(params(&agent, "critic."), critic, "the critics learned");

        agent.set_policy_frozen(false);
        agent.update(&replay).expect("update");
        assert_ne!(params(&agent, "policy."), policy, "thawed, it learns again");
        assert_ne!(agent.alpha(), alpha);
    }
}
