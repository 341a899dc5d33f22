//! Weight publication: the policy version counter, the newest weights every weight stream
//! follows (newest wins), and the acting prior that travels with them.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use dvac_agent::LambdaPrior;
use dvac_proto::v1::PolicyWeights;
use tokio::sync::watch;

/// The newest published policy and its version.
pub struct Publisher {
    version: AtomicU64,
    /// The acting prior of the latest publication, where it is not the configured one. Its lock
    /// also orders publications: versions go out in the order they are numbered.
    acting: Mutex<Option<LambdaPrior>>,
    weights: watch::Sender<Arc<PolicyWeights>>,
}

impl Publisher {
    /// A publisher whose next publication is version `version + 1`.
    pub fn new(version: u64) -> Self {
        let (weights, _) = watch::channel(Arc::new(PolicyWeights::default()));
        Self { version: AtomicU64::new(version), acting: Mutex::new(None), weights }
    }

    fn acting(&self) -> std::sync::MutexGuard<'_, Option<LambdaPrior>> {
        // A prior is replaced whole: a poisoned lock still holds a valid one.
        self.acting.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Publishes `safetensors` (after `updates` updates) as the next version, with the prior
    /// actors act with from their next episode (`None`: the configured one); returns the
    /// version.
    pub fn publish(&self, updates: u64, safetensors: Vec<u8>, acting: Option<LambdaPrior>) -> u64 {
        let (lambda, lambda_max) = dvac_transport::wire::prior_to_weights(acting.as_ref());
        let mut held = self.acting();
        let version = self.version.fetch_add(1, Ordering::AcqRel) + 1;
        *held = acting;
        let published_unix_ms = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .ok()
            .map(|d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX));
        let weights = PolicyWeights { version, updates, safetensors, lambda, lambda_max, published_unix_ms };
        self.weights.send_replace(Arc::new(weights));
        version
    }

    /// The newest published version (the restored one before the first publication).
    pub fn version(&self) -> u64 {
        self.version.load(Ordering::Acquire)
    }

    /// Sets the acting prior registering actors get before the first publication.
    pub fn set_acting_prior(&self, acting: Option<LambdaPrior>) {
        *self.acting() = acting;
    }

    /// The acting prior of the latest publication (`None`: the configured prior).
    pub fn acting_prior(&self) -> Option<LambdaPrior> {
        self.acting().clone()
    }

    /// A receiver of published weights.
    pub fn subscribe(&self) -> watch::Receiver<Arc<PolicyWeights>> {
        self.weights.subscribe()
    }
}
