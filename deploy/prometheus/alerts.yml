# Alert rules for a DVAC-rs cluster (loaded by prometheus.yml). Every metric named here is
# checked against a live learner's and actor's /metrics by tests/tests/deploy.rs.
groups:
  - name: dvac
    rules:
      - alert: DvacLearnerDown
        expr: up{job="dvac-learner"} == 0
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "The learner's /metrics has not answered for a minute."
      - alert: DvacTrainingStalled
        expr: rate(dvac_updates_total[5m]) == 0 and dvac_connected_actors > 0
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "Actors are connected but no DVAC update ran for 5 minutes."
      - alert: DvacNoActors
        expr: dvac_connected_actors == 0
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "No actor has streamed for 5 minutes."
      - alert: DvacActorsGone
        expr: increase(dvac_actors_gone_total[15m]) > 3
        labels: {severity: warning}
        annotations:
          summary: "More than 3 actors went away in 15 minutes (crashes or network trouble)."
      - alert: DvacBatchesRejected
        # stale_run is left out: a restarted actor's predecessor's last in-flight batches are
        # refused that way, which is expected after every actor restart.
        expr: sum by (reason) (rate(dvac_transitions_rejected_total{reason!="stale_run"}[5m])) > 0
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "Batches are being refused ({{ $labels.reason }}): a misconfigured or hostile peer."
      - alert: DvacCheckpointFailing
        expr: increase(dvac_checkpoint_errors_total[30m]) > 0
        labels: {severity: critical}
        annotations:
          summary: "Checkpoints fail (full or unwritable directory); training goes on unprotected."
      - alert: DvacPolicyLagHigh
        expr: max(dvac_actor_policy_lag) > 20
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "An actor acts with a policy more than 20 versions old."
      - alert: DvacStreamsRefused
        expr: increase(dvac_streams_refused_total[15m]) > 0
        labels: {severity: warning}
        annotations:
          summary: "Streams were refused at service.max_streams; raise it or find the leak."
      - alert: DvacActorReconnecting
        expr: increase(dvac_actor_reconnects_total[15m]) > 5
        labels: {severity: warning}
        annotations:
          summary: "An actor re-registered more than 5 times in 15 minutes."
