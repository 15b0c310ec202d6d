# The two commands of the README. Each installs what is missing first.
.PHONY: console test setup bench

# Opens the operator console on the simulated rig.
console:
	@scripts/setup.sh release
	@target/release/cathnav console

# Runs the whole test suite (what CI runs).
test:
	@scripts/setup.sh dev
	@scripts/test.sh

setup:
	@scripts/setup.sh release

bench:
	@scripts/setup.sh release
	@target/release/cathnav sim bench
