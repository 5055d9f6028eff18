# The two commands of the README, plus the benchmarks. Each target provisions
# what it needs (libmujoco 3.17.0 into .mujoco/) by itself.
CARGO ?= cargo
export CARGO_TERM_COLOR ?= never

.PHONY: demo test bench dist mujoco toolchain

toolchain:
	@command -v $(CARGO) >/dev/null 2>&1 || { echo "make: cargo not found; install Rust >= 1.95 from https://rustup.rs" >&2; exit 1; }

mujoco:
	@scripts/provision-mujoco.sh >/dev/null

# The main job on the embedded default: an env server and the optimizer on loopback.
demo: toolchain mujoco
	$(CARGO) build --workspace --bins
	target/debug/ccqd demo

# The whole test suite: Rust unit, integration and cross-process tests, then
# the Python client's tests in a virtualenv this makes itself (.venv/).
test: toolchain mujoco
	$(CARGO) build --workspace --bins
	$(CARGO) test --workspace
	scripts/python-tests.sh

# The release bundle: dist/ccqd-VERSION-x86_64-linux.tar.gz (release binaries
# that find libmujoco in the bundle's lib/, configs, certificates script) and
# the Python client's wheel beside it. docs/deployment.md installs from it.
dist: toolchain mujoco
	scripts/dist.sh

# Speed checks; they print ratios measured in one run.
bench: toolchain mujoco
	$(CARGO) build --release --workspace --bins
	$(CARGO) bench -p ccqd-envserver --bench throughput
	$(CARGO) bench -p ccqd-envserver --bench memory
	$(CARGO) bench -p ccqd-tests --bench me_generation
	$(CARGO) bench -p ccqd-tests --bench fleet
	$(CARGO) bench -p ccqd-optimizer --bench training
	$(CARGO) bench -p ccqd-optimizer --bench generation
