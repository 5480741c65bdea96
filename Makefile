# The two entry points of the README. Both provision first (scripts/setup.sh is idempotent).
.PHONY: setup demo test install-capi

setup:
	@bash scripts/setup.sh

demo: setup
	cargo run --release --locked -p mosaic-firmware-host --bin mosaic -- demo

test: setup
	bash scripts/test.sh

# The C interface for C and C++ binaries, with pkg-config files (README, "C interface").
PREFIX ?= /usr/local
install-capi: setup
	bash scripts/install-capi.sh "$(PREFIX)"
