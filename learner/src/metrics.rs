//! The learner's Prometheus metrics: names `dvac_*`, counters end in `_total`, durations in
//! seconds, labels of low cardinality only (transport, reject reason, λ bucket, network, actor).

use dvac_transport::batch::RejectReason;
use dvac_transport::telemetry;
use prometheus::{
    Gauge, GaugeVec, Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, IntGaugeVec, Opts,
    Registry,
};

/// Upper edges of the λ buckets of the per-λ episode histograms.
pub const LAMBDA_BUCKETS: [f64; 5] = [0.5, 2.0, 5.0, 10.0, f64::INFINITY];

/// The label of the λ bucket holding `lambda`.
pub fn lambda_bucket(lambda: f64) -> &'static str {
    const LABELS: [&str; 5] = ["0-0.5", "0.5-2", "2-5", "5-10", "10+"];
    let i = LAMBDA_BUCKETS.iter().position(|&edge| lambda < edge).unwrap_or(LABELS.len() - 1);
    LABELS[i]
}

/// Every learner metric.
#[derive(Clone)]
pub struct Metrics {
    /// The registry they are in (served on `/metrics`).
    pub registry: Registry,
    /// Transitions inserted into the replay.
    pub env_steps: IntCounter,
    /// Episodes reported by actors.
    pub episodes: IntCounter,
    /// Reward sum per episode.
    pub episode_reward: Histogram,
    /// Sigmoid cost sum per episode.
    pub episode_cost: Histogram,
    /// Reward sum per episode by λ bucket.
    pub episode_reward_by_lambda: HistogramVec,
    /// Cost sum per episode by λ bucket.
    pub episode_cost_by_lambda: HistogramVec,
    /// Updates applied.
    pub updates: IntCounter,
    /// Seconds per update.
    pub update_duration: Histogram,
    /// Latest losses by network (`critic`, `cost_critic`, `actor`).
    pub loss: GaugeVec,
    /// Current temperature α.
    pub alpha: Gauge,
    /// 1 once the policy is frozen (`run.freeze_policy_at_env_steps`), else 0.
    pub policy_frozen: Gauge,
    /// The baselines' one λ (`sac-pid`: the PI(D) controller's output; `sac-lag`: the fixed
    /// value); 0 for DVAC, whose λ is drawn per episode.
    pub lagrange_lambda: Gauge,
    /// DVAC: the upper end of the λ prior drawn from now (opens under the λ curriculum).
    pub lambda_prior_max: Gauge,
    /// Mean critic values of the latest update's batch, by critic (`q`: twin Q at replay
    /// pairs, `q_c`: cost critic at replay pairs, `conservative`: Q_c at replay actions minus at
    /// the policy's) — the scale the λ search reads Q_c on.
    pub critic_value: GaugeVec,
    /// Transitions held in the replay.
    pub replay_size: IntGauge,
    /// Sampled transitions per inserted transition (updates × batch / env steps).
    pub samples_per_insert: Gauge,
    /// Newest published policy version.
    pub policy_version: IntGauge,
    /// Published version minus the version each actor last acted with.
    pub actor_policy_lag: IntGaugeVec,
    /// Actors with an open stream or a recent batch.
    pub connected_actors: IntGauge,
    /// Registrations, by outcome (`new`, `restart`, `reconnect`, `refused`).
    pub registrations: IntCounterVec,
    /// Encoded bytes of accepted batches, by transport.
    pub bytes_received: IntCounterVec,
    /// Transitions accepted, by transport.
    pub transitions_received: IntCounterVec,
    /// Transitions in acknowledgements handed to the transport, by transport (every one of
    /// them is in the replay buffer before its ack is sent).
    pub transitions_acked: IntCounterVec,
    /// Refused batches, by reason.
    pub rejected: IntCounterVec,
    /// Times an insert had to wait for training (actors slowed).
    pub limiter_insert_waits: IntCounter,
    /// Seconds inserts spent waiting for training.
    pub limiter_insert_wait_seconds: prometheus::Counter,
    /// Times the training loop waited for data.
    pub limiter_update_waits: IntCounter,
    /// Weight publications.
    pub weights_published: IntCounter,
    /// Checkpoints written.
    pub checkpoints: IntCounter,
    /// Checkpoint writes that failed (training goes on).
    pub checkpoint_errors: IntCounter,
    /// Actors declared gone (no open stream and no batch within the actor timeout, or replaced
    /// by a new run of the same id).
    pub actors_gone: IntCounter,
    /// Episodes that were in progress when their actor went away; their transitions stay in
    /// the replay, their summaries never arrive.
    pub partial_episodes_dropped: IntCounter,
    /// Transition or weight streams refused because `service.max_streams` were open.
    pub streams_refused: IntCounter,
    /// Open gRPC streams, by kind (`transitions`, `weights`).
    pub open_streams: IntGaugeVec,
    /// On-policy learning (CPO): transitions acted with an older policy version than the
    /// rollout being gathered, counted in the env steps and never learned from.
    pub stale_transitions: IntCounter,
    /// On-policy learning (CPO): transitions in the rollouts updates learned from.
    pub rollout_transitions: IntCounter,
    /// The trust-region baselines' latest step, by figure (`kl`, `max_kl`, `constraint`,
    /// `step_fraction`, `behaviour_kl`).
    pub trust_region: GaugeVec,
}

impl Metrics {
    /// Creates and registers every metric in a fresh registry.
    pub fn new() -> Self {
        let registry = telemetry::registry();
        let counter = |name: &str, help: &str| telemetry::register(&registry, IntCounter::new(name, help));
        let counter_vec = |name: &str, help: &str, labels: &[&str]| {
            telemetry::register(&registry, IntCounterVec::new(Opts::new(name, help), labels))
        };
        let gauge = |name: &str, help: &str| telemetry::register(&registry, Gauge::new(name, help));
        let int_gauge = |name: &str, help: &str| telemetry::register(&registry, IntGauge::new(name, help));
        let histogram = |name: &str, help: &str, buckets: Vec<f64>| {
            telemetry::register(&registry, Histogram::with_opts(HistogramOpts::new(name, help).buckets(buckets)))
        };
        let histogram_vec = |name: &str, help: &str, buckets: Vec<f64>| {
            telemetry::register(
                &registry,
                HistogramVec::new(HistogramOpts::new(name, help).buckets(buckets), &["lambda_bucket"]),
            )
        };
        let reward_buckets = vec![-50.0, -10.0, -1.0, 0.0, 1.0, 2.0, 5.0, 10.0, 20.0, 30.0, 50.0];
        let cost_buckets = vec![0.0, 1.0, 5.0, 10.0, 25.0, 50.0, 100.0, 200.0, 400.0, 1000.0];
        let rejected = counter_vec("dvac_transitions_rejected_total", "Batches refused, by reason.", &["reason"]);
        for reason in RejectReason::ALL {
            rejected.with_label_values(&[reason.label()]);
        }
        let bytes_received = counter_vec(
            "dvac_transport_bytes_received_total",
            "Bytes of accepted transition batches, by transport.",
            &["transport"],
        );
        let transitions_received =
            counter_vec("dvac_transitions_received_total", "Transitions accepted, by transport.", &["transport"]);
        let transitions_acked = counter_vec(
            "dvac_transitions_acked_total",
            "Transitions in acknowledgements sent to actors, by transport.",
            &["transport"],
        );
        for transport in ["shm", "grpc"] {
            bytes_received.with_label_values(&[transport]);
            transitions_received.with_label_values(&[transport]);
            transitions_acked.with_label_values(&[transport]);
        }
        let loss = telemetry::register(
            &registry,
            GaugeVec::new(Opts::new("dvac_loss", "Latest loss by network."), &["network"]),
        );
        let actor_policy_lag = telemetry::register(
            &registry,
            IntGaugeVec::new(
                Opts::new("dvac_actor_policy_lag", "Newest policy version minus the one the actor last acted with."),
                &["actor"],
            ),
        );
        let critic_value = telemetry::register(
            &registry,
            GaugeVec::new(Opts::new("dvac_critic_value", "Mean critic values of the latest batch."), &["critic"]),
        );
        let open_streams = telemetry::register(
            &registry,
            IntGaugeVec::new(Opts::new("dvac_open_streams", "Open gRPC streams, by kind."), &["kind"]),
        );
        for kind in ["transitions", "weights"] {
            open_streams.with_label_values(&[kind]);
        }
        let trust_region = telemetry::register(
            &registry,
            GaugeVec::new(
                Opts::new("dvac_trust_region", "CPO and OffTRC: figures of the latest trust-region step."),
                &["figure"],
            ),
        );
        // Every figure from the start (0 until a trust-region step sets it), so that scrapes
        // and dashboards see the family for every algorithm.
        for figure in ["kl", "max_kl", "constraint", "step_fraction", "behaviour_kl"] {
            trust_region.with_label_values(&[figure]);
        }
        Self {
            stale_transitions: counter(
                "dvac_stale_transitions_total",
                "On-policy learning: transitions acted with an older policy version, discarded (counted in env steps).",
            ),
            rollout_transitions: counter(
                "dvac_rollout_transitions_total",
                "On-policy learning: transitions in the rollouts updates learned from.",
            ),
            trust_region,
            env_steps: counter("dvac_env_steps_total", "Transitions inserted into the replay buffer."),
            episodes: counter("dvac_episodes_total", "Episodes reported by actors."),
            episode_reward: histogram("dvac_episode_reward", "Reward sum per episode.", reward_buckets.clone()),
            episode_cost: histogram("dvac_episode_cost", "Sigmoid cost sum per episode.", cost_buckets.clone()),
            episode_reward_by_lambda: histogram_vec(
                "dvac_episode_reward_by_lambda",
                "Reward sum per episode, by the episode's λ bucket.",
                reward_buckets,
            ),
            episode_cost_by_lambda: histogram_vec(
                "dvac_episode_cost_by_lambda",
                "Cost sum per episode, by the episode's λ bucket.",
                cost_buckets,
            ),
            updates: counter("dvac_updates_total", "DVAC updates applied."),
            update_duration: histogram(
                "dvac_update_duration_seconds",
                "Seconds per DVAC update.",
                telemetry::exponential(1e-4, 2.0, 14),
            ),
            loss,
            alpha: gauge("dvac_alpha", "Entropy temperature α."),
            policy_frozen: gauge(
                "dvac_policy_frozen",
                "1 once the policy and α are frozen and only the critics learn (run.freeze_policy_at_env_steps), else 0.",
            ),
            lagrange_lambda: gauge(
                "dvac_lambda",
                "λ of the sac-pid (PI(D) controller output) and sac-lag (fixed) baselines; 0 for DVAC.",
            ),
            lambda_prior_max: gauge(
                "dvac_lambda_prior_max",
                "DVAC: the largest λ the prior draws now (the λ curriculum opens it; 0 during its hold); \
                 0 for the baselines.",
            ),
            critic_value,
            replay_size: int_gauge("dvac_replay_size", "Transitions in the replay buffer."),
            samples_per_insert: gauge(
                "dvac_samples_per_insert",
                "Sampled transitions per inserted transition (updates × batch size / env steps).",
            ),
            policy_version: int_gauge("dvac_policy_version", "Newest published policy version."),
            actor_policy_lag,
            connected_actors: int_gauge("dvac_connected_actors", "Actors with an open stream or a recent batch."),
            registrations: counter_vec("dvac_registrations_total", "Actor registrations, by outcome.", &["outcome"]),
            bytes_received,
            transitions_received,
            transitions_acked,
            rejected,
            limiter_insert_waits: counter(
                "dvac_limiter_insert_waits_total",
                "Inserts that waited for training to catch up (actors slowed).",
            ),
            limiter_insert_wait_seconds: {
                telemetry::register(
                    &registry,
                    prometheus::Counter::new(
                        "dvac_limiter_insert_wait_seconds_total",
                        "Seconds inserts waited for training to catch up.",
                    ),
                )
            },
            limiter_update_waits: counter("dvac_limiter_update_waits_total", "Times training waited for new data."),
            weights_published: counter("dvac_weights_published_total", "Policy weight publications."),
            checkpoints: counter("dvac_checkpoints_total", "Checkpoints written."),
            checkpoint_errors: counter("dvac_checkpoint_errors_total", "Checkpoint writes that failed."),
            actors_gone: counter("dvac_actors_gone_total", "Actors declared gone (timed out or replaced)."),
            partial_episodes_dropped: counter(
                "dvac_partial_episodes_dropped_total",
                "Episodes in progress when their actor went away.",
            ),
            streams_refused: counter("dvac_streams_refused_total", "Streams refused at the service.max_streams limit."),
            open_streams,
            registry,
        }
    }

    /// Prometheus text of every metric.
    pub fn render(&self) -> String {
        telemetry::render(&self.registry)
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lambda_buckets_cover_the_line() {
        assert_eq!(lambda_bucket(0.0), "0-0.5");
        assert_eq!(lambda_bucket(0.5), "0.5-2");
        assert_eq!(lambda_bucket(4.9), "2-5");
        assert_eq!(lambda_bucket(9.0), "5-10");
        assert_eq!(lambda_bucket(25.0), "10+");
    }

    #[test]
    fn every_metric_is_named_dvac_and_counters_end_in_total() {
        let m = Metrics::new();
        m.updates.inc();
        m.registrations.with_label_values(&["new"]).inc();
        m.actor_policy_lag.with_label_values(&["1"]).set(2);
        m.loss.with_label_values(&["actor"]).set(1.0);
        let text = m.render();
        for family in m.registry.gather() {
            let name = family.name();
            if name.starts_with("process_") {
                continue;
            }
            assert!(name.starts_with("dvac_"), "{name}");
            if family.get_field_type() == prometheus::proto::MetricType::COUNTER {
                assert!(name.ends_with("_total"), "{name}");
            }
        }
        assert!(text.contains("dvac_updates_total 1"), "{text}");
        assert!(text.contains("dvac_transitions_rejected_total{reason=\"non_finite\"} 0"), "{text}");
    }
}
