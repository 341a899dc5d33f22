//! The trust-region baselines' checkpoints: a round trip is bit-exact, and the loaded agent
//! updates exactly as the one that was saved; configs name their table's keys.

use std::collections::BTreeMap;

use dvac_agent::cpo::Rollout;
use dvac_agent::offtrc::{OffTrcReplay, OffTrcRow};
use dvac_agent::{Algorithm, DvacConfig, TrustAgent, TrustLearner, checkpoint};

const OBS: usize = 3;
const ACT: usize = 2;
const HORIZON: u32 = 50;

fn config(algorithm: Algorithm) -> DvacConfig {
    let mut config = DvacConfig { algorithm, ..DvacConfig::default() };
    config.cpo.hidden = vec![8, 8];
    config.cpo.value_epochs = 2;
    config.offtrc.hidden = vec![8, 8];
    config.offtrc.value_epochs = 3;
    config.offtrc.latest_steps = 20;
    config.offtrc.batch_steps = 60;
    config
}

/// `n` rows of two envs interleaved, a deterministic function of `k`.
fn rollout(n: usize, k: f32) -> Rollout {
    let x = |i: usize, j: usize| ((i * 7 + j * 3) as f32 * 0.37 + k).sin();
    Rollout {
        obs: (0..n * OBS).map(|i| x(i, 1)).collect(),
        action: (0..n * ACT).map(|i| 0.9 * x(i, 2)).collect(),
        reward: (0..n).map(|i| x(i, 3)).collect(),
        cost: (0..n).map(|i| x(i, 4).abs()).collect(),
        next_obs: (0..n * OBS).map(|i| x(i, 5)).collect(),
        done: (0..n).map(|i| i % 17 == 16).collect(),
        terminal: vec![false; n],
        env: (0..n as u32).map(|i| i % 2).collect(),
    }
}

fn replay(r: &Rollout) -> OffTrcReplay {
    let mut replay = OffTrcReplay::new(100);
    for i in 0..r.len() {
        replay.push(
            u64::from(r.env[i]),
            OffTrcRow {
                obs: r.obs[i * OBS..(i + 1) * OBS].to_vec(),
                action: r.action[i * ACT..(i + 1) * ACT].to_vec(),
                log_prob: -1.5,
                reward: r.reward[i],
                cost: r.cost[i],
                next_obs: r.next_obs[i * OBS..(i + 1) * OBS].to_vec(),
                done: r.done[i],
                terminal: r.terminal[i],
            },
        );
    }
    replay
}

fn update(agent: &mut TrustAgent, k: f32) {
    let data = rollout(120, k);
    match agent.learner_mut() {
        TrustLearner::Cpo(cpo) => {
            cpo.update(&data).expect("cpo update");
        }
        TrustLearner::OffTrc(offtrc) => {
            offtrc.update(&replay(&data)).expect("offtrc update");
        }
    }
}

fn weights(agent: &TrustAgent) -> Vec<u8> {
    checkpoint::trust_policy_weights(agent).expect("weights")
}

#[test]
fn both_round_trip_bit_exactly_and_resume_as_if_never_stopped() {
    for algorithm in [Algorithm::Cpo, Algorithm::OffTrc] {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut agent = TrustAgent::new(config(algorithm), OBS, ACT, HORIZON).expect("agent");
        update(&mut agent, 0.0);
        update(&mut agent, 1.0);
        let counters = BTreeMap::from([("env_steps".to_owned(), 240)]);
        let path = checkpoint::save_trust(&agent, dir.path(), &counters, 2, &[]).expect("save");
        let (mut loaded, manifest) = checkpoint::load_trust(&path, HORIZON).expect("load");
        assert_eq!(manifest.config.algorithm, algorithm);
        assert_eq!(manifest.counters, counters);
        assert_eq!(loaded.updates(), 2);
        assert_eq!(weights(&loaded), weights(&agent), "{algorithm:?}: the policy, bit for bit");
        assert_eq!(manifest.lambda(), Some(0.0), "evaluated at its one λ");
        // The values, their Adam state and the generator came back too: the next updates agree
        // bit for bit.
        for k in [2.0, 3.0] {
            update(&mut agent, k);
            update(&mut loaded, k);
        }
        assert_eq!(weights(&loaded), weights(&agent), "{algorithm:?}: resumed updates");
        let resaved = checkpoint::save_trust(&loaded, dir.path(), &counters, 2, &[]).expect("save");
        let again = checkpoint::save_trust(&agent, dir.path(), &counters, 3, &[]).expect("save");
        let bytes = |p: &std::path::Path| std::fs::read(p.join(checkpoint::WEIGHTS_FILE)).expect("read");
        assert_eq!(bytes(&resaved), bytes(&again), "{algorithm:?}: every tensor, values and moments");
        // Evaluation reads the policy alone; an actor-critic loader refuses with the reason.
        let (model, _) = checkpoint::load_cost_model(&path).expect("policy only");
        assert_eq!((model.obs_dim(), model.act_dim()), (OBS, ACT));
        assert!(model.cost_values(&[0.0; OBS + ACT + 1]).is_err(), "no cost critic to search with");
        assert!(model.twin_values(&[0.0; OBS + ACT + 1]).is_err(), "no twins to calibrate");
        let err = checkpoint::load(&path).err().expect("not a DVAC checkpoint").to_string();
        assert!(err.contains("not an actor-critic"), "{err}");
    }
}

#[test]
fn a_trust_config_names_its_table_and_refuses_dvac_keys() {
    let err = DvacConfig::from_toml("algorithm = \"cpo\"\n[cpo]\nmax_kl = -1.0\n").expect_err("range").to_string();
    assert!(err.contains("cpo.max_kl"), "{err}");
    let err = DvacConfig::from_toml("algorithm = \"offtrc\"\n[offtrc]\nupdate_every_env_steps = 0\n")
        .expect_err("range")
        .to_string();
    assert!(err.contains("offtrc.update_every_env_steps"), "{err}");
    let err = DvacConfig::from_toml("algorithm = \"cpo\"\nhidden = [32]\n").expect_err("ignored key").to_string();
    assert!(err.contains("hidden") && err.contains("[cpo] table"), "{err}");
    let err = DvacConfig::from_toml("algorithm = \"cpo\"\n[cpo]\nhorizon = 10\n").expect_err("not a key").to_string();
    assert!(err.contains("horizon"), "{err}");
    let ok = DvacConfig::from_toml("algorithm = \"offtrc\"\n[offtrc]\nmax_kl = 0.002\nseed = 4\n").expect("valid");
    assert_eq!((ok.policy_hidden(), ok.run_seed(), ok.trained_budget()), (&[64, 64][..], 4, Some(25.0)));
    let err = dvac_agent::Dvac::new(ok, 3, 2).err().expect("not DVAC").to_string();
    assert!(err.contains("offtrc"), "{err}");
}
