//! The gated λ hold on a real agent: it opens the prior from the update its bar is met, and a
//! checkpoint keeps where it ended.
#![allow(missing_docs)]

use std::collections::BTreeMap;

use dvac_agent::{Dvac, DvacConfig, LambdaPrior, Replay, Transition, checkpoint, w_of_lambda};

#[test]
fn a_gated_hold_opens_the_prior_from_the_update_its_bar_is_met_and_checkpoints_keep_it() {
    let config = DvacConfig {
        lambda_prior: LambdaPrior::UniformW { lambda_max: 0.3 },
        lambda_curriculum_start: 2,
        lambda_curriculum_updates: 4,
        lambda_curriculum_gate_return: Some(10.0),
        lambda_curriculum_gate_episodes: 2,
        lambda_curriculum_start_max: 50,
        ..DvacConfig::default()
    };
    let mut agent =
        Dvac::new(DvacConfig { hidden: vec![4], batch_size: 2, replay_capacity: 4, ..config }, 2, 1).expect("agent");
    let mut replay = Replay::new(2, 1, 4);
    for i in 0..4 {
        let (obs, next) = ([i as f32, 0.5], [0.5, i as f32]);
        let t = Transition {
            obs: &obs,
            action: &[0.1],
            reward: 1.0,
            cost: 0.5,
            next_obs: &next,
            terminated: false,
            truncated: false,
            lambda: 0.0,
        };
        replay.insert(&t).expect("valid");
    }
    agent.observe_episode(2.0, 0.0).expect("finite");
    for _ in 0..5 {
        agent.update(&replay).expect("update");
    }
    assert_eq!(agent.hold_ended_at(), None, "past lambda_curriculum_start, one episode of two");
    assert_eq!(agent.prior().lambda_max(), 0.0, "the hold draws λ = 0 alone");
    agent.observe_episode(4.0, 0.0).expect("finite");
    assert_eq!(agent.hold_ended_at(), None, "2 and 4: below the bar");
    agent.update(&replay).expect("update");
    assert_eq!(agent.hold_ended_at(), None);
    agent.observe_episode(17.0, 0.0).expect("finite");
    agent.update(&replay).expect("update");
    // 4 and 17 average 10.5: the hold ended at the update that saw it, the 7th (6 before).
    assert_eq!((agent.hold_ended_at(), agent.updates()), (Some(6), 7));
    let opened = w_of_lambda(agent.prior().lambda_max());
    assert!((opened - w_of_lambda(0.3) / 4.0).abs() < 1e-12, "one update of four: {opened}");

    let dir = tempfile::tempdir().expect("tmp");
    let path = checkpoint::save(&agent, dir.path(), &BTreeMap::new(), 1).expect("save");
    let (loaded, manifest) = checkpoint::load(&path).expect("load");
    assert_eq!(&manifest.hold, agent.hold());
    assert_eq!((loaded.hold_ended_at(), loaded.prior()), (Some(6), agent.prior()), "a resumed run stays open");
}

#[test]
fn a_gate_alone_is_a_curriculum_too() {
    // No start and no opening span: the gate alone still holds λ = 0 until its bar is met.
    let config = DvacConfig {
        lambda_prior: LambdaPrior::UniformW { lambda_max: 0.3 },
        lambda_curriculum_gate_return: Some(10.0),
        lambda_curriculum_gate_episodes: 1,
        lambda_curriculum_start_max: 1_000,
        ..DvacConfig::default()
    };
    let mut agent = Dvac::new(config, 2, 1).expect("agent");
    assert_eq!(agent.prior().lambda_max(), 0.0, "held");
    assert_eq!(agent.acting_prior().map(|p| p.lambda_max()), Some(0.0), "actors are held too");
    agent.observe_episode(12.0, 0.0).expect("finite");
    assert_eq!(agent.hold_ended_at(), None, "the hold ends at the next update");
}
