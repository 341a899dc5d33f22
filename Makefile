# DVAC-rs entry points. Every target bootstraps MuJoCo first (deploy/fetch-mujoco.sh, idempotent).
CARGO ?= cargo
# Two cores: one build job per core, and the test harness runs two tests at a time.
export CARGO_BUILD_JOBS ?= 2
export RUST_TEST_THREADS ?= 2

.PHONY: all mujoco build demo test lint fmt bench bench-envs bench-learner clean

all: build

mujoco:
	@./deploy/fetch-mujoco.sh

build: mujoco
	$(CARGO) build --release --workspace --bins

# The main job. Until the distributed runtime lands (issue 4) it rolls out PointGoal1 with the
# scripted goal seeker, random actions and the freeze policy (one summary line each), then trains
# DVAC on PointGoal1 in one process for a short budget and writes a checkpoint (runs/demo).
demo: build
	@for policy in goal-seeker random freeze; do \
	  RUST_LOG=$${RUST_LOG:-warn} ./target/release/dvac-actor rollout --task PointGoal1 --policy $$policy --envs 4 --episodes 8 --seed 1 \
	    | tail -n 1 || exit 1; \
	done
	@RUST_LOG=$${RUST_LOG:-warn} ./target/release/dvac-actor serial --task PointGoal1 --config deploy/configs/serial-smoke.toml \
	  --envs 4 --env-steps 20000 --report-every 5000 --checkpoint-dir runs/demo

# Everything CI runs: formatting, lints, then the whole test suite (unit, MuJoCo and
# multi-process integration tests).
test: mujoco lint
	$(CARGO) build --workspace --bins
	$(CARGO) test --workspace

lint:
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --workspace --all-targets -- -D warnings

fmt:
	$(CARGO) fmt --all

bench: bench-envs bench-learner

# Env steps/s of every task against the raw mj_step rate of the same model (JSON lines).
bench-envs: mujoco
	$(CARGO) bench -p dvac-envs --bench envs

# DVAC updates/s (batch 256, [256, 256]) on 1 and 2 threads against the measured matmul rate.
bench-learner:
	$(CARGO) bench -p dvac-agent --bench learner

clean:
	$(CARGO) clean
