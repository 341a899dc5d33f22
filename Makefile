# DVAC-rs entry points. Every target bootstraps MuJoCo first (deploy/fetch-mujoco.sh, idempotent).
CARGO ?= cargo
# Two cores: one build job per core, and the test harness runs two tests at a time.
export CARGO_BUILD_JOBS ?= 2
export RUST_TEST_THREADS ?= 2

.PHONY: all mujoco tools build demo results paper soak rehearsal test lint fmt bench bench-envs bench-learner bench-transport clean

all: build

mujoco:
	@./deploy/fetch-mujoco.sh

build: mujoco
	$(CARGO) build --release --workspace --bins

# The main job: a local training cluster — one learner and two actor processes over iceoryx2
# shared memory (TRANSPORT=grpc for gRPC over loopback) — trains DVAC on PointGoal1 with
# deploy/configs/dvac.toml (about 3 minutes on two cores, then the λ grid, the search and the
# plots), shows progress on stderr, writes checkpoints, logs and a metrics snapshot to
# runs/demo (cleared first: a learner resumes from the checkpoints it finds), and ends with
# one JSON line. CONFIG=deploy/configs/smoke.toml is the one-minute smoke run; ENV_STEPS=N
# overrides the config's env-step budget.
CONFIG ?= deploy/configs/dvac.toml
TRANSPORT ?= shm
ENV_STEPS ?=
demo: build
	@rm -rf runs/demo
	@RUST_LOG=$${RUST_LOG:-warn} ./target/release/dvac-learner cluster --config $(CONFIG) \
	  --actors 2 --transport $(TRANSPORT) --run-dir runs/demo $(if $(ENV_STEPS),--env-steps $(ENV_STEPS))

# The experiments of docs/RESULTS.md (DVAC vs SAC-PID at 3 budgets and SAC at λ = 0.6, the
# adaptation to 4 / 12 hazards, the main job on two more seeds): about 30 minutes on two cores, into runs/results.
results: build
	@./deploy/results/run.sh

# The paper's Figure 3 and Table I (deploy/results/paper.sh): every task × method × seed at
# 2·10⁶ env steps, resumable, into runs/paper; about 9 hours on two cores for all of it. Pick
# a subset with TASKS=, METHODS=, SEEDS= (e.g. make paper TASKS=CarGoal1 METHODS=dvac).
paper: build
	@./deploy/results/paper.sh

# Soak: the smoke cluster for SOAK_MINUTES while actor 2 is killed (SIGKILL) and restarted
# every SOAK_KILL_EVERY_S seconds and the learner every SOAK_LEARNER_KILL_EVERY_S (SIGKILL, then
# a restart on its checkpoints; 0: never); ends with one JSON line (`lost` must be 0, the
# memory series flat).
SOAK_MINUTES ?= 10
SOAK_KILL_EVERY_S ?= 30
SOAK_LEARNER_KILL_EVERY_S ?= 240
SOAK_SAMPLE_EVERY_S ?= 30
soak: build
	@rm -rf runs/soak
	@RUST_LOG=$${RUST_LOG:-warn} ./target/release/dvac-learner soak --config deploy/configs/soak.toml \
	  --minutes $(SOAK_MINUTES) --kill-every-s $(SOAK_KILL_EVERY_S) --sample-every-s $(SOAK_SAMPLE_EVERY_S) \
	  --learner-kill-every-s $(SOAK_LEARNER_KILL_EVERY_S) \
	  --transport $(TRANSPORT) --run-dir runs/soak

# The multi-host rehearsal (deploy/rehearsal.sh): learner and actors in network namespaces of
# their own, gRPC over TLS with a token, delay and loss (netem, or a relay and iptables where the
# kernel lacks netem), a partition; needs root.
rehearsal: build
	@./deploy/rehearsal.sh

# The deploy files' checkers (promtool, kubernetes-validate) into .tools, for make test.
tools:
	@./deploy/fetch-tools.sh

# Everything CI runs: formatting, lints, then the whole test suite (unit, MuJoCo and
# multi-process integration tests, and the deploy files read by their consumers' tools).
test: mujoco tools lint
	$(CARGO) build --workspace --bins
	$(CARGO) test --workspace

lint:
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --workspace --all-targets -- -D warnings

fmt:
	$(CARGO) fmt --all

bench: bench-envs bench-learner bench-transport

# Env steps/s of every task against the raw mj_step rate of the same model (JSON lines).
bench-envs: mujoco
	$(CARGO) bench -p dvac-envs --bench envs

# DVAC updates/s at [256, 256] / batch 256 and [64, 64] / batch 128, on 1 and 2 update threads,
# against the measured matmul rate (JSON lines, with speedup_vs_1_thread).
bench-learner:
	$(CARGO) bench -p dvac-agent --bench learner
	$(CARGO) bench -p dvac-agent --bench checkpoint

# Transitions/s over shared memory and gRPC between two processes, weight-broadcast latency,
# and local clusters (smoke run, main job; 1 and 2 learner threads) against the learner's
# one-thread stand-alone rate, with the limiter's wait counters (JSON lines).
bench-transport: mujoco
	$(CARGO) build --release --workspace --bins
	$(CARGO) bench -p dvac-learner --bench transport

clean:
	$(CARGO) clean
