//! The `dvac.v1.Learner` gRPC service: registration, the transition stream (validated, flow
//! controlled, acknowledged in order) and the weight stream (newest wins).

use std::pin::Pin;
use std::sync::Arc;

use dvac_proto::v1::learner_server::Learner;
use dvac_proto::v1::{
    BatchAck, PolicyWeights, RegisterRequest, RegisterResponse, RunConfig, TransitionBatch, WeightsRequest,
};
use dvac_transport::batch::{BatchView, Reject, RejectReason};
use dvac_transport::wire::prior_to_wire;
use prost::Message;
use tokio::sync::{mpsc, watch};
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use crate::state::{Shared, StreamKind, StreamSlot};
use dvac_transport::TransportKind;

/// The gRPC status a reject is answered with.
pub fn status_of(reject: &Reject) -> Status {
    let message = format!("{}: {}", reject.reason.label(), reject.detail);
    match reject.reason {
        RejectReason::UnknownActor => Status::not_found(message),
        RejectReason::StaleRun => Status::failed_precondition(message),
        RejectReason::TooLarge => Status::resource_exhausted(message),
        RejectReason::Unauthenticated => Status::unauthenticated(message),
        RejectReason::WrongDims
        | RejectReason::NonFinite
        | RejectReason::BadFlag
        | RejectReason::BadLambda
        | RejectReason::NegativeCost
        | RejectReason::BadEpisode
        | RejectReason::OutOfOrder
        | RejectReason::Malformed => Status::invalid_argument(message),
    }
}

/// The interceptor in front of `dvac.v1.Learner`: with a configured token, a call without
/// `authorization: Bearer <token>` (compared in constant time) is refused with UNAUTHENTICATED
/// and counted as `dvac_transitions_rejected_total{reason="unauthenticated"}`.
pub fn authenticator(shared: Arc<Shared>) -> impl FnMut(Request<()>) -> Result<Request<()>, Status> + Clone {
    move |request: Request<()>| {
        let Some(token) = &shared.config.service.auth_token else { return Ok(request) };
        let presented = request.metadata().get(dvac_transport::auth::METADATA_KEY).and_then(|v| v.to_str().ok());
        if presented.is_some_and(|h| token.accepts(h)) {
            Ok(request)
        } else {
            shared.count_reject(RejectReason::Unauthenticated);
            Err(Status::unauthenticated("a valid `authorization: Bearer <token>` is required"))
        }
    }
}

/// This machine's host name, as actors report theirs (shared memory only on the same host).
pub fn hostname() -> String {
    nix::unistd::gethostname().ok().and_then(|h| h.into_string().ok()).unwrap_or_default()
}

/// The service.
#[derive(Clone)]
pub struct LearnerService {
    shared: Arc<Shared>,
    hostname: String,
    shm_offered: bool,
    shutdown: watch::Receiver<bool>,
}

impl LearnerService {
    /// A service over `shared`; `shm_offered` when the shared-memory ingest is running. Open
    /// streams end when `shutdown` turns true, so that a graceful server stop completes.
    pub fn new(shared: Arc<Shared>, shm_offered: bool, shutdown: watch::Receiver<bool>) -> Self {
        Self { shared, hostname: hostname(), shm_offered, shutdown }
    }

    fn stream_slot(&self, kind: StreamKind) -> Result<StreamSlot, Status> {
        self.shared.open_stream(kind).ok_or_else(|| {
            tracing::warn!(kind = kind.label(), max = self.shared.config.service.max_streams, "stream refused");
            Status::resource_exhausted(format!(
                "{} {} streams are open, the configured maximum (service.max_streams)",
                self.shared.config.service.max_streams,
                kind.label()
            ))
        })
    }

    fn run_config(&self, actor_id: u64, registrations: u64) -> RunConfig {
        let c = &self.shared.config;
        let options = dvac_envs_options_toml(c.run.hazards, c.run.horizon);
        RunConfig {
            task: c.run.task.clone(),
            task_options_toml: options,
            // The baselines' one λ, or DVAC's curriculum as far as it has opened (both then
            // follow with the weights).
            lambda_prior: Some(prior_to_wire(
                &self.shared.acting_prior().unwrap_or_else(|| c.agent.lambda_prior.clone()),
            )),
            seed: actor_run_seed(c.agent.run_seed(), actor_id, registrations),
            envs: c.run.envs_per_actor as u32,
            batch_transitions: c.service.batch_transitions as u32,
            max_batches_in_flight: c.service.max_batches_in_flight as u32,
            max_message_bytes: c.service.max_message_bytes as u64,
            warmup_steps: c.run.actor_warmup_steps,
            obs_dim: self.shared.shape.obs_dim as u32,
            act_dim: self.shared.shape.act_dim as u32,
            hidden: c.agent.policy_hidden().iter().map(|&h| h as u32).collect(),
            log_std_min: c.agent.policy_log_std().0,
            log_std_max: c.agent.policy_log_std().1,
            trajectories: self.shared.shape.trajectories.present(),
        }
    }
}

/// The run seed of registration `registrations` of actor `actor_id` (validated to fit 32 bits at
/// registration; a larger id would have been refused before reaching here).
fn actor_run_seed(seed: u64, actor_id: u64, registrations: u64) -> u64 {
    let id = u32::try_from(actor_id).unwrap_or(u32::MAX);
    dvac_core::Stream::ActorRun(id).seed(seed, registrations)
}

/// Task options as the TOML text `RunConfig.task_options_toml` carries.
fn dvac_envs_options_toml(hazards: Option<usize>, horizon: u32) -> String {
    let mut out = format!("horizon = {horizon}\n");
    if let Some(h) = hazards {
        out.push_str(&format!("hazards = {h}\n"));
    }
    out
}

type AckStream = Pin<Box<dyn Stream<Item = Result<BatchAck, Status>> + Send>>;
type WeightStream = Pin<Box<dyn Stream<Item = Result<PolicyWeights, Status>> + Send>>;

#[tonic::async_trait]
impl Learner for LearnerService {
    async fn register(&self, request: Request<RegisterRequest>) -> Result<Response<RegisterResponse>, Status> {
        let req = request.into_inner();
        let refuse = |status: Status| {
            self.shared.metrics.registrations.with_label_values(&["refused"]).inc();
            Err(status)
        };
        if req.actor_id == 0 || u32::try_from(req.actor_id).is_err() {
            return refuse(Status::invalid_argument(format!("actor_id must be in 1..={}", u32::MAX)));
        }
        if req.run_id == 0 {
            return refuse(Status::invalid_argument("run_id must be a non-zero random number"));
        }
        let mut wants_shm = false;
        for (i, &value) in req.transports.iter().enumerate() {
            match TransportKind::try_from(value) {
                Ok(kind) => wants_shm |= kind == TransportKind::Shm,
                Err(e) => return refuse(Status::invalid_argument(format!("transports[{i}]: {e}"))),
            }
        }
        if let Some(env) = &req.env
            && !env.task.is_empty()
        {
            let shape = &self.shared.shape;
            if env.task != self.shared.config.run.task {
                return refuse(Status::failed_precondition(format!(
                    "the learner trains {}, the actor asked for {}",
                    self.shared.config.run.task, env.task
                )));
            }
            if env.obs_dim as usize != shape.obs_dim || env.act_dim as usize != shape.act_dim {
                return refuse(Status::failed_precondition(format!(
                    "the learner's networks take obs {} / act {}, the actor's env has obs {} / act {}",
                    shape.obs_dim, shape.act_dim, env.obs_dim, env.act_dim
                )));
            }
        }
        let outcome = match self.shared.register(req.actor_id, req.run_id) {
            Ok(registration) => registration.label(),
            Err(refused) => return refuse(Status::resource_exhausted(refused.to_string())),
        };
        self.shared.metrics.registrations.with_label_values(&[outcome]).inc();
        let registrations = self.shared.metrics.registrations.with_label_values(&[outcome]).get();
        let shm = self.shm_offered && wants_shm && !req.hostname.is_empty() && req.hostname == self.hostname;
        tracing::info!(actor = req.actor_id, run = req.run_id, outcome, shm, "actor registered");
        Ok(Response::new(RegisterResponse {
            config: Some(self.run_config(req.actor_id, registrations)),
            transport: if shm { TransportKind::Shm } else { TransportKind::Grpc }.wire(),
            shm_service: if shm { self.shared.config.shm_service() } else { String::new() },
            learner_run_id: self.shared.learner_run_id,
        }))
    }

    type StreamTransitionsStream = AckStream;

    async fn stream_transitions(
        &self,
        request: Request<Streaming<TransitionBatch>>,
    ) -> Result<Response<Self::StreamTransitionsStream>, Status> {
        let slot = self.stream_slot(StreamKind::Transitions)?;
        let mut inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(self.shared.config.service.max_batches_in_flight + 1);
        let shared = Arc::clone(&self.shared);
        let mut shutdown = self.shutdown.clone();
        tokio::spawn(async move {
            let _slot = slot;
            let mut stream_actor: Option<u64> = None;
            loop {
                let next = tokio::select! {
                    next = inbound.message() => next,
                    _ = shutdown.wait_for(|&v| v) => break,
                };
                let message = match next {
                    Ok(Some(m)) => m,
                    Ok(None) => break,
                    Err(status) => {
                        // Oversized or undecodable messages are the peer's fault and counted;
                        // a cancelled or reset stream is not.
                        let reason = match status.code() {
                            tonic::Code::OutOfRange | tonic::Code::ResourceExhausted => Some(RejectReason::TooLarge),
                            _ if dvac_proto::codec::is_decode_error(&status) => Some(RejectReason::Malformed),
                            _ => None,
                        };
                        if let Some(reason) = reason {
                            shared.count_reject(reason);
                            let _ = tx.send(Err(status_of(&Reject::new(reason, status.message().to_owned())))).await;
                        }
                        break;
                    }
                };
                let bytes = message.encoded_len();
                let view = BatchView::from_proto(&message);
                let result = match shared.check(&view) {
                    Ok(()) => {
                        if stream_actor.is_none() {
                            stream_actor = Some(view.actor_id);
                            shared.stream_opened(view.actor_id, true);
                        }
                        shared.admit(view.count).await;
                        shared.commit(&view, TransportKind::Grpc, bytes)
                    }
                    Err(reject) => Err(reject),
                };
                match result {
                    Ok(ack) => {
                        let ack = BatchAck {
                            sequence: ack.sequence,
                            accepted: ack.accepted,
                            policy_version: ack.policy_version,
                            stop: ack.stop,
                        };
                        let accepted = u64::from(ack.accepted);
                        if tx.send(Ok(ack)).await.is_err() {
                            break;
                        }
                        shared.metrics.transitions_acked.with_label_values(&["grpc"]).inc_by(accepted);
                    }
                    Err(reject) => {
                        shared.count_reject(reject.reason);
                        tracing::warn!(actor = view.actor_id, reason = reject.reason.label(), detail = %reject.detail,
                            "batch refused");
                        let _ = tx.send(Err(status_of(&reject))).await;
                        break;
                    }
                }
            }
            if let Some(actor) = stream_actor {
                shared.stream_opened(actor, false);
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    type WeightsStream = WeightStream;

    async fn weights(&self, request: Request<WeightsRequest>) -> Result<Response<Self::WeightsStream>, Status> {
        let req = request.into_inner();
        if !self.shared.is_current(req.actor_id, req.run_id) {
            return Err(Status::not_found(format!(
                "actor {} run {} is not registered (register first)",
                req.actor_id, req.run_id
            )));
        }
        let slot = self.stream_slot(StreamKind::Weights)?;
        let mut have = req.have_version;
        let mut weights = self.shared.subscribe_weights();
        let mut shutdown = self.shutdown.clone();
        let (tx, rx) = mpsc::channel(1);
        tokio::spawn(async move {
            let _slot = slot;
            loop {
                let newest = Arc::clone(&weights.borrow_and_update());
                if newest.version > have {
                    have = newest.version;
                    if tx.send(Ok(PolicyWeights::clone(&newest))).await.is_err() {
                        break;
                    }
                }
                tokio::select! {
                    changed = weights.changed() => if changed.is_err() { break },
                    _ = shutdown.wait_for(|&v| v) => break,
                }
            }
        });
        let stream = ReceiverStream::new(rx);
        Ok(Response::new(Box::pin(stream)))
    }
}
