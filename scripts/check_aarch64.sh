#!/usr/bin/env bash
# Builds the workspace for aarch64 Linux (a Jetson's CPU) on an x86_64 machine and runs it there
# under qemu-user: the EuRoC V1_01 replay of `make demo`, compared with the same replay run
# natively; the same sequence through the C interface from a C and a C++ program, compared with
# that replay; and with --tests a set of the runtime's and the CLI's test binaries as well.
#
# Needs: rustup (it adds the aarch64-unknown-linux-gnu standard library), the Debian packages
# gcc-aarch64-linux-gnu, g++-aarch64-linux-gnu and qemu-user (installed with apt-get when run as
# root), and the aarch64 onnxruntime wheel of export/requirements.txt's version from PyPI
# (downloaded into .ort/aarch64/). ONNX Runtime reads the CPU's make from /proc/cpuinfo and
# crashes on an x86_64 one, so the emulated runs see an ARM Cortex-A78AE's (a Jetson Orin's core)
# bound over it in a private mount namespace (unshare: root, or a kernel that allows user
# namespaces).
#
# Usage: bash scripts/check_aarch64.sh [--tests]
# Run scripts/setup.sh first (the native replay and the comparison use .venv and .ort).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
TARGET=aarch64-unknown-linux-gnu
RUN_TESTS=0
[[ "${1:-}" == "--tests" ]] && RUN_TESTS=1

missing=()
command -v aarch64-linux-gnu-gcc >/dev/null || missing+=(gcc-aarch64-linux-gnu)
command -v aarch64-linux-gnu-g++ >/dev/null || missing+=(g++-aarch64-linux-gnu)
command -v qemu-aarch64 >/dev/null || missing+=(qemu-user)
if ((${#missing[@]})); then
  if command -v apt-get >/dev/null && [[ "$(id -u)" == 0 ]]; then
    echo "[aarch64] installing ${missing[*]}"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "[aarch64] error: install ${missing[*]} (Debian / Ubuntu: apt-get install ${missing[*]})" >&2
    exit 1
  fi
fi
rustup target list --installed | grep -qx "$TARGET" || rustup target add "$TARGET"

ORT_VERSION="$(sed -n 's/^onnxruntime==//p' export/requirements.txt)"
ORT_ARM=".ort/aarch64/libonnxruntime.so.$ORT_VERSION"
if [[ ! -f "$ORT_ARM" ]]; then
  echo "[aarch64] downloading the aarch64 onnxruntime $ORT_VERSION wheel from PyPI"
  tmp="$(mktemp -d)"
  .venv/bin/python -m pip download --quiet --no-deps --only-binary=:all: \
    --platform manylinux_2_28_aarch64 --python-version 3.11 "onnxruntime==$ORT_VERSION" -d "$tmp"
  mkdir -p .ort/aarch64
  .venv/bin/python - "$tmp" "$ORT_ARM" <<'PY'
import pathlib, shutil, sys, zipfile
wheel = next(pathlib.Path(sys.argv[1]).glob("onnxruntime-*.whl"))
name = "onnxruntime/capi/" + pathlib.Path(sys.argv[2]).name
with zipfile.ZipFile(wheel) as z, z.open(name) as src, open(sys.argv[2] + ".tmp", "wb") as dst:
    shutil.copyfileobj(src, dst)
pathlib.Path(sys.argv[2] + ".tmp").rename(sys.argv[2])
PY
  rm -rf "$tmp"
fi

export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
echo "[aarch64] building for $TARGET"
cargo build --release --locked --target "$TARGET" -p mosaic-firmware-host -p mosaic-capi
cargo build --release --locked -p mosaic-firmware-host

work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
cpu="$work/cpuinfo"
for n in 0 1; do
  printf 'processor\t: %s\nBogoMIPS\t: 62.50\nFeatures\t: fp asimd evtstrm aes pmull sha1 sha2 crc32 atomics fphp asimdhp cpuid asimdrdm lrcpc dcpop asimddp\nCPU implementer\t: 0x41\nCPU architecture: 8\nCPU variant\t: 0x1\nCPU part\t: 0xd42\nCPU revision\t: 1\n\n' "$n"
done > "$cpu"
runner="$work/qemu-runner"
printf '#!/bin/sh\nexport QEMU_LD_PREFIX=/usr/aarch64-linux-gnu MOSAIC_ORT_LIB=%s\nexec qemu-aarch64 "$@"\n' \
  "$ROOT/$ORT_ARM" > "$runner"
chmod +x "$runner"
# Everything emulated runs in a private mount namespace with the ARM /proc/cpuinfo.
emulated() {
  local ns=(unshare -m --propagation private)
  [[ "$(id -u)" == 0 ]] || ns=(unshare -rm --propagation private)
  "${ns[@]}" bash -c 'mount --bind "$1" /proc/cpuinfo && shift && exec "$@"' _ "$cpu" "$@"
}

seq=data/eval/euroc_V1_01_easy
echo "[aarch64] replay of $seq: native, then emulated (about a minute)"
./target/release/mosaic replay --seq "$seq" --model models/mosaic-v1 --out "$work/x86" > "$work/x86.txt"
emulated "$runner" "target/$TARGET/release/mosaic" replay --seq "$seq" --model models/mosaic-v1 \
  --out "$work/arm" > "$work/arm.txt"
for f in x86 arm; do
  echo "  $f: $(grep -E '^ATE +[0-9]' "$work/$f.txt" | tr -s ' '); $(grep -E '^windows ' "$work/$f.txt" | tr -s ' ')"
done
.venv/bin/python - "$work/x86/trajectory.tum" "$work/arm/trajectory.tum" <<'PY'
import sys
import numpy as np
a, b = (np.loadtxt(p, comments="#") for p in sys.argv[1:])
if a.shape != b.shape or np.any(a[:, 0] != b[:, 0]):
    sys.exit(f"[aarch64] the trajectories differ in their poses: {a.shape} against {b.shape}")
d = np.linalg.norm(a[:, 1:4] - b[:, 1:4], axis=1).max()
print(f"  {len(a)} poses at the same times; largest position difference {d * 1e6:.1f} um")
if d > 1e-3:
    sys.exit("[aarch64] the aarch64 trajectory is more than 1 mm from the native one")
PY

# The C interface as a C or C++ program on the board links it: the test programs of capi/tests,
# cross-compiled with warnings as errors against the aarch64 libmosaic_edge.so, stream the same
# sequence through mosaic.h (MosaicOptions filled by the aarch64 compiler: MOSAIC_NO_ZUPT, which
# does nothing for a drone, makes them open through it) and through mosaic.hpp. Their poses must
# be the emulated replay's, byte for byte, as they are natively (capi/tests/c_abi.rs).
lib="$ROOT/target/$TARGET/release"
for lang in c cpp; do
  case $lang in
    c) compiler=aarch64-linux-gnu-gcc std=-std=c11 src=c/replay_csv.c ;;
    cpp) compiler=aarch64-linux-gnu-g++ std=-std=c++17 src=cpp/replay_csv.cpp ;;
  esac
  "$compiler" "$std" -Wall -Wextra -Werror -pedantic -I capi/include "capi/tests/$src" \
    -L"$lib" -lmosaic_edge -Wl,-rpath,"$lib" -o "$work/replay_$lang"
done
echo "[aarch64] the same sequence through the C interface, from C and from C++ (emulated)"
for lang in c cpp; do
  emulated "$runner" "$work/replay_$lang" models/mosaic-v1 drone "$seq/imu.csv" "$work/$lang.tum" 0 2 \
    > "$work/$lang.json" 2> "$work/$lang.err" || { cat "$work/$lang.err" >&2; exit 1; }
  grep -v '^#' "$work/arm/trajectory.tum" | cmp -s - "$work/$lang.tum" ||
    { echo "[aarch64] the $lang program's poses are not the emulated replay's" >&2; exit 1; }
  echo "  $lang: $(grep -c . "$work/$lang.tum") poses, the emulated replay's byte for byte; $(head -1 "$work/$lang.err")"
done

if ((RUN_TESTS)); then
  export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="$runner"
  t=(--release --locked --target "$TARGET")
  echo "[aarch64] tests under emulation (ONNX Runtime is ~250x slower emulated: the heavy suites are left out)"
  emulated cargo test "${t[@]}" -p mosaic-runtime --lib
  for name in fault_policies ekf_jacobians ekf_consistency ekf_health zero_velocity resample_stream wire_golden \
    wire_stream wire_corpus_replay bundle_errors model_parity window_parity no_alloc_pipeline pipeline_oracle \
    yaw_average gyro_units; do
    emulated cargo test "${t[@]}" -p mosaic-runtime --test "$name"
  done
  emulated cargo test "${t[@]}" -p mosaic-firmware-host --bin mosaic
fi
echo "[aarch64] done"
