# Unit tests of alerts.yml: `promtool test rules deploy/prometheus/alerts.test.yml` (make test
# runs it, tests/tests/deploy_tools.rs). Every alert fires on the series that should fire it and
# stays quiet on a healthy one.
rule_files:
  - alerts.yml

evaluation_interval: 1m

tests:
  - name: the learner's scrape fails for a minute
    interval: 1m
    input_series:
      - series: 'up{job="dvac-learner", instance="learner:9100"}'
        values: '1 1 0 0 0 0'
      - series: 'up{job="dvac-actor", instance="actor-0:9201"}'
        values: '1x5'
    alert_rule_test:
      - eval_time: 2m
        alertname: DvacLearnerDown
        exp_alerts: []
      - eval_time: 4m
        alertname: DvacLearnerDown
        exp_alerts:
          - exp_labels: {severity: critical, job: dvac-learner, instance: "learner:9100"}
            exp_annotations:
              summary: "The learner's /metrics has not answered for a minute."

  - name: training stalls with actors connected, and not without
    interval: 1m
    input_series:
      - series: 'dvac_updates_total{job="dvac-learner", instance="learner:9100"}'
        values: '0+100x5 500x15'
      - series: 'dvac_connected_actors{job="dvac-learner", instance="learner:9100"}'
        values: '2x20'
    alert_rule_test:
      - eval_time: 5m
        alertname: DvacTrainingStalled
        exp_alerts: []
      - eval_time: 18m
        alertname: DvacTrainingStalled
        exp_alerts:
          - exp_labels: {severity: warning, job: dvac-learner, instance: "learner:9100"}
            exp_annotations:
              summary: "Actors are connected but no DVAC update ran for 5 minutes."
  - name: a learner with no actors is not a stalled one
    interval: 1m
    input_series:
      - series: 'dvac_updates_total{job="dvac-learner", instance="learner:9100"}'
        values: '500x20'
      - series: 'dvac_connected_actors{job="dvac-learner", instance="learner:9100"}'
        values: '0x20'
    alert_rule_test:
      - eval_time: 18m
        alertname: DvacTrainingStalled
        exp_alerts: []
      - eval_time: 18m
        alertname: DvacNoActors
        exp_alerts:
          - exp_labels: {severity: warning, job: dvac-learner, instance: "learner:9100"}
            exp_annotations:
              summary: "No actor has streamed for 5 minutes."
  - name: a healthy learner trains with its actors
    interval: 1m
    input_series:
      - series: 'dvac_updates_total{job="dvac-learner", instance="learner:9100"}'
        values: '0+2000x20'
      - series: 'dvac_connected_actors{job="dvac-learner", instance="learner:9100"}'
        values: '2x20'
      - series: 'up{job="dvac-learner", instance="learner:9100"}'
        values: '1x20'
      - series: 'dvac_actors_gone_total{job="dvac-learner", instance="learner:9100"}'
        values: '0 0 1 1 1 1 1 2 2 2 2 2 2 2 2 2 2 2 2 2 2'
      - series: 'dvac_transitions_rejected_total{job="dvac-learner", instance="learner:9100", reason="stale_run"}'
        values: '0+3x20'
      - series: 'dvac_checkpoint_errors_total{job="dvac-learner", instance="learner:9100"}'
        values: '0x20'
      - series: 'dvac_actor_policy_lag{job="dvac-actor", instance="actor-0:9201"}'
        values: '4x20'
      - series: 'dvac_streams_refused_total{job="dvac-learner", instance="learner:9100"}'
        values: '0x20'
      - series: 'dvac_actor_reconnects_total{job="dvac-actor", instance="actor-0:9201"}'
        values: '0 0 0 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1'
    alert_rule_test:
      - {eval_time: 19m, alertname: DvacLearnerDown, exp_alerts: []}
      - {eval_time: 19m, alertname: DvacTrainingStalled, exp_alerts: []}
      - {eval_time: 19m, alertname: DvacNoActors, exp_alerts: []}
      - {eval_time: 19m, alertname: DvacActorsGone, exp_alerts: []}
      - {eval_time: 19m, alertname: DvacBatchesRejected, exp_alerts: []}
      - {eval_time: 19m, alertname: DvacCheckpointFailing, exp_alerts: []}
      - {eval_time: 19m, alertname: DvacPolicyLagHigh, exp_alerts: []}
      - {eval_time: 19m, alertname: DvacStreamsRefused, exp_alerts: []}
      - {eval_time: 19m, alertname: DvacActorReconnecting, exp_alerts: []}

  - name: actors keep going away
    interval: 1m
    input_series:
      - series: 'dvac_actors_gone_total{job="dvac-learner", instance="learner:9100"}'
        values: '0+1x20'
    alert_rule_test:
      - eval_time: 2m
        alertname: DvacActorsGone
        exp_alerts: []
      - eval_time: 10m
        alertname: DvacActorsGone
        exp_alerts:
          - exp_labels: {severity: warning, job: dvac-learner, instance: "learner:9100"}
            exp_annotations:
              summary: "More than 3 actors went away in 15 minutes (crashes or network trouble)."

  - name: batches refused for a bad shape, not for a stale run
    interval: 1m
    input_series:
      - series: 'dvac_transitions_rejected_total{job="dvac-learner", instance="learner:9100", reason="shape"}'
        values: '0+5x20'
      - series: 'dvac_transitions_rejected_total{job="dvac-learner", instance="learner:9100", reason="stale_run"}'
        values: '0+5x20'
    alert_rule_test:
      - eval_time: 3m
        alertname: DvacBatchesRejected
        exp_alerts: []
      - eval_time: 15m
        alertname: DvacBatchesRejected
        exp_alerts:
          - exp_labels: {severity: warning, reason: shape}
            exp_annotations:
              summary: "Batches are being refused (shape): a misconfigured or hostile peer."

  - name: a checkpoint fails once
    interval: 1m
    input_series:
      - series: 'dvac_checkpoint_errors_total{job="dvac-learner", instance="learner:9100"}'
        values: '0 0 0 0 0 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1'
    alert_rule_test:
      - eval_time: 4m
        alertname: DvacCheckpointFailing
        exp_alerts: []
      - eval_time: 10m
        alertname: DvacCheckpointFailing
        exp_alerts:
          - exp_labels: {severity: critical, job: dvac-learner, instance: "learner:9100"}
            exp_annotations:
              summary: "Checkpoints fail (full or unwritable directory); training goes on unprotected."

  - name: one actor acts with an old policy for ten minutes
    interval: 1m
    input_series:
      - series: 'dvac_actor_policy_lag{job="dvac-actor", instance="actor-0:9201"}'
        values: '3x30'
      - series: 'dvac_actor_policy_lag{job="dvac-actor", instance="actor-1:9202"}'
        values: '3 3 3 3 3 25x25'
    alert_rule_test:
      - eval_time: 10m
        alertname: DvacPolicyLagHigh
        exp_alerts: []
      - eval_time: 20m
        alertname: DvacPolicyLagHigh
        exp_alerts:
          - exp_labels: {severity: warning}
            exp_annotations:
              summary: "An actor acts with a policy more than 20 versions old."

  - name: a stream is refused at max_streams
    interval: 1m
    input_series:
      - series: 'dvac_streams_refused_total{job="dvac-learner", instance="learner:9100"}'
        values: '0 0 0 0 1x16'
    alert_rule_test:
      - eval_time: 3m
        alertname: DvacStreamsRefused
        exp_alerts: []
      - eval_time: 6m
        alertname: DvacStreamsRefused
        exp_alerts:
          - exp_labels: {severity: warning, job: dvac-learner, instance: "learner:9100"}
            exp_annotations:
              summary: "Streams were refused at service.max_streams; raise it or find the leak."

  - name: an actor re-registers over and over
    interval: 1m
    input_series:
      - series: 'dvac_actor_reconnects_total{job="dvac-actor", instance="actor-0:9201"}'
        values: '0+1x20'
    alert_rule_test:
      - eval_time: 4m
        alertname: DvacActorReconnecting
        exp_alerts: []
      - eval_time: 12m
        alertname: DvacActorReconnecting
        exp_alerts:
          - exp_labels: {severity: warning, job: dvac-actor, instance: "actor-0:9201"}
            exp_annotations:
              summary: "An actor re-registered more than 5 times in 15 minutes."
