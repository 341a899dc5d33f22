//! The policy-only [`Policy`] acts exactly as the learner's networks from the blob the learner
//! publishes, and refuses blobs that do not fit.
#![allow(missing_docs)]

use dvac_agent::{ActMode, AgentError, Dvac, DvacConfig, Policy, WeightsError, checkpoint};
use rand::SeedableRng;
use safetensors::Dtype;

fn agent() -> Dvac {
    let config = DvacConfig { hidden: vec![8, 8], batch_size: 2, replay_capacity: 4, ..DvacConfig::default() };
    Dvac::new(config, 3, 2).expect("agent")
}

#[test]
fn the_published_blob_acts_exactly_as_the_learner() {
    let agent = agent();
    let policy = Policy::from_safetensors(&checkpoint::policy_weights(&agent).expect("blob"), agent.policy_shape())
        .expect("policy");
    let obs: Vec<f32> = (0..12).map(|i| (i as f32 * 0.37).sin()).collect();
    let w = [0.0, 0.2, 0.5, 0.9];
    for mode in [ActMode::Deterministic, ActMode::Sample] {
        let mut r1 = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut r2 = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let learner = agent.act(&obs, &w, mode, &mut r1).expect("act");
        let actor = policy.act(&obs, &w, mode, &mut r2).expect("act");
        assert_eq!(learner, actor, "{mode:?}");
        assert_eq!(actor.len(), 8);
    }
    assert!(matches!(policy.act(&obs[..5], &w, ActMode::Sample, &mut rand::rng()), Err(AgentError::Dimension { .. })));
}

#[test]
fn a_blob_of_another_shape_or_with_bad_values_is_refused() {
    let agent = agent();
    let blob = checkpoint::policy_weights(&agent).expect("blob");
    let mut wider = agent.policy_shape();
    wider.hidden = vec![16, 8];
    match Policy::from_safetensors(&blob, wider) {
        Err(WeightsError::Tensor { name, reason }) => {
            assert_eq!(name, "policy.w0");
            assert!(reason.contains("shape"), "{reason}");
        }
        other => panic!("expected a shape error, got {:?}", other.err()),
    }
    assert!(matches!(Policy::from_safetensors(b"not a file", agent.policy_shape()), Err(WeightsError::Format(_))));
    let mut deeper = agent.policy_shape();
    deeper.hidden = vec![8, 8, 8];
    assert!(matches!(Policy::from_safetensors(&blob, deeper), Err(WeightsError::Count { got: 6, expected: 8 })));

    // A NaN anywhere is refused by name.
    let shape = agent.policy_shape();
    let tensors = shape.tensors();
    let mut data: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(name, dims)| (name.clone(), dims.clone(), vec![0u8; 4 * dims.iter().product::<usize>()]))
        .collect();
    data[3].2[..4].copy_from_slice(&f32::NAN.to_le_bytes());
    let views = data
        .iter()
        .map(|(n, d, b)| (n.clone(), safetensors::tensor::TensorView::new(Dtype::F32, d.clone(), b).expect("view")));
    let bytes = safetensors::serialize(views, None).expect("serialize");
    match Policy::from_safetensors(&bytes, shape) {
        Err(WeightsError::Tensor { name, reason }) => {
            assert_eq!((name.as_str(), reason.contains("non-finite")), ("policy.b1", true))
        }
        other => panic!("expected a NaN error, got {:?}", other.err()),
    }
}
