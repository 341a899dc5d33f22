# DVAC-rs entry points. Every target bootstraps MuJoCo first (deploy/fetch-mujoco.sh, idempotent).
CARGO ?= cargo
# Two cores: one build job per core, and the test harness runs two tests at a time.
export CARGO_BUILD_JOBS ?= 2
export RUST_TEST_THREADS ?= 2

.PHONY: all mujoco build demo test lint fmt bench bench-envs clean

all: build

mujoco:
	@./deploy/fetch-mujoco.sh

build: mujoco
	$(CARGO) build --release --workspace --bins

# The main job. Until the learner lands (issues 3-4) it rolls out PointGoal1 with the scripted
# goal seeker, random actions and the freeze policy and prints one summary line for each.
demo: build
	@for policy in goal-seeker random freeze; do \
	  RUST_LOG=$${RUST_LOG:-warn} ./target/release/dvac-actor rollout --task PointGoal1 --policy $$policy --envs 4 --episodes 8 --seed 1 \
	    | tail -n 1 || exit 1; \
	done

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

bench: bench-envs

# Env steps/s of every task against the raw mj_step rate of the same model (JSON lines).
bench-envs: mujoco
	$(CARGO) bench -p dvac-envs --bench envs

clean:
	$(CARGO) clean
