# The two entry points of the README. Both provision first (scripts/setup.sh is idempotent); the
# demo needs only the ONNX Runtime library, the tests the Python environment as well.
.PHONY: setup setup-runtime demo test install-capi

setup:
	@bash scripts/setup.sh

setup-runtime:
	@bash scripts/setup.sh --runtime

demo: setup-runtime
	cargo run --release --locked -p mosaic-firmware-host --bin mosaic -- demo

test: setup
	bash scripts/test.sh

# The C interface for C and C++ binaries, with pkg-config files (README, "C interface").
PREFIX ?= /usr/local
install-capi: setup-runtime
	bash scripts/install-capi.sh "$(PREFIX)"
