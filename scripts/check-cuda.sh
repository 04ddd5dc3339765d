#!/usr/bin/env bash
# Build `cspr` with `--features cuda` on a machine that has no GPU, no NVIDIA driver and no
# CUDA toolkit: nvcc, the CUDA headers and the CUDA libraries come from NVIDIA's PyPI wheels
# (CUDA 13.0 Update 2, the `nvidia-*` CUDA-13 wheels, which all unpack into one CUDA-root-like
# tree, nvidia/cu13/{bin,nvvm,include,lib}), installed with pip into .whl/cuda (gitignored).
#
#   scripts/check-cuda.sh            install the wheels if absent, then cargo build --release --features cuda
#   scripts/check-cuda.sh --env      print the exports the build uses (for `eval`), build nothing
#
# Idempotent: the wheels are installed only when .whl/cuda lacks them (or the pins below change);
# a second run only rebuilds what changed. Needs no GPU: the compute capability is not probed
# (nvidia-smi) but taken from CUDA_COMPUTE_CAP (default 90, i.e. sm_90a: H100/H200 only).
#
# Why CUDA 13.0: the CUDA-12 `nvidia-cuda-nvcc-cu12` wheels carry only ptxas/libnvvm (no nvcc,
# cicc, cudafe++), while the CUDA-13 `nvidia-cuda-nvcc` wheel carries the whole compiler. And the
# PTX that candle embeds is JIT-compiled by the driver at run time, so the toolkit must be no newer
# than the driver of the GPU machine: 13.0 emits PTX ISA 9.0, which driver 580 (CUDA 13.0) loads.
#
# The driver library libcuda.so.1 is not in any wheel (it comes with the NVIDIA driver), yet cudarc
# (feature dynamic-linking, chosen by candle-core) links -lcuda. For the link only, this script
# compiles a stub libcuda.so (soname libcuda.so.1, every cu* entry point returns
# CUDA_ERROR_STUB_LIBRARY = 34) into nvidia/cu13/lib/stubs/; at run time the real driver's
# libcuda.so.1 is used. The binary then needs, besides the driver, these wheel libraries at run time
# (ldd: NEEDED libcurand.so.10 libcublas.so.13 libcudart.so.13, and libcublasLt.so.13 through
# libcublas), all in .whl/cuda/nvidia/cu13/lib; point LD_LIBRARY_PATH at them. libnvrtc is linked
# (-lnvrtc) but dropped by --as-needed: no nvrtc symbol is used, so it is not needed at run time.
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"

PYTHON=${PYTHON:-python3}
WHL="$ROOT/.whl/cuda"          # pip --target dir
CUDA="$WHL/nvidia/cu13"        # the CUDA root the wheels make
# CUDA 13.0 Update 2 (13.0.2), exact pins, installed with --no-deps (these wheels' only
# dependencies are each other: nvcc -> nvvm, cuda-runtime, cuda-crt).
PINS=(
  nvidia-cuda-nvcc==13.0.88      # bin/nvcc, ptxas, fatbinary, nvlink, cudafe++, bin2c, nvcc.profile
  nvidia-nvvm==13.0.88           # nvvm/bin/cicc, nvvm/libdevice/libdevice.10.bc, lib/libnvvm.so.4
  nvidia-cuda-crt==13.0.88       # include/crt/* (host_config.h, ...) nvcc needs
  nvidia-cuda-runtime==13.0.96   # include/cuda.h cuda_runtime.h cuda_fp16/bf16/fp8.h ..., lib/libcudart.so.13
  nvidia-cuda-cccl==13.0.85      # include/cccl/{cub,thrust,cuda,nv} (candle's sort/reduce kernels)
  nvidia-cuda-nvrtc==13.0.88     # lib/libnvrtc.so.13 (cudarc feature nvrtc)
  nvidia-cublas==13.1.0.3        # lib/libcublas.so.13 libcublasLt.so.13 (cudarc cublas, cublaslt)
  nvidia-curand==10.4.0.35       # lib/libcurand.so.10 (cudarc curand)
)

export CUDA_HOME="$CUDA"                       # cudaforge (nvcc lookup) and cudarc (link search: lib, lib/stubs)
export NVCC="$CUDA/bin/nvcc"                   # cudaforge: first choice for nvcc
export PATH="$CUDA/bin:$PATH"                  # cudarc runs `nvcc --version` from PATH
export CUDARC_CUDA_VERSION=13000               # cudarc: bindings for CUDA 13.0 (same as nvcc --version says)
export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-90}"  # cudaforge/candle-kernels: no nvidia-smi probe; 90 -> sm_90a
export CUDAFORGE_THREADS="${CUDAFORGE_THREADS:-$(nproc)}"  # parallel nvcc jobs in candle-kernels' build
# Its own target dir: the cuda binary needs libcuda.so.1 to start, so it must not replace the
# plain one in target/release.
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$ROOT/target/cuda}"
TARGET_DIR="$CARGO_TARGET_DIR"

if [[ "${1:-}" == "--env" ]]; then
  for v in CUDA_HOME NVCC CUDARC_CUDA_VERSION CUDA_COMPUTE_CAP CUDAFORGE_THREADS; do
    printf 'export %s=%q\n' "$v" "${!v}"
  done
  printf 'export PATH=%q:"$PATH"\n' "$CUDA/bin"
  exit 0
fi

# --- 1. wheels -------------------------------------------------------------------------------
pins_txt=$(printf '%s\n' "${PINS[@]}")
if [[ -x "$CUDA/bin/nvcc" && -f "$WHL/.pins" && "$(cat "$WHL/.pins")" == "$pins_txt" ]]; then
  echo "check-cuda: wheels already in $WHL"
else
  echo "check-cuda: installing ${PINS[*]} into $WHL"
  rm -rf "$WHL" "$WHL.tmp"
  mkdir -p "$(dirname "$WHL")"
  PIP_ROOT_USER_ACTION=ignore "$PYTHON" -m pip install --disable-pip-version-check --no-warn-script-location -q \
    --no-deps --no-compile --only-binary=:all: --target "$WHL.tmp" "${PINS[@]}"
  printf '%s\n' "$pins_txt" >"$WHL.tmp/.pins"
  mv "$WHL.tmp" "$WHL"
fi

# --- 2. CUDA-root touches: unversioned .so names for the linker, the libcuda link stub -------
# (the wheels ship only the sonames, e.g. libcublas.so.13; `-lcublas` wants libcublas.so)
for so in libcudart.so.13 libnvrtc.so.13 libcublas.so.13 libcublasLt.so.13 libcurand.so.10; do
  [[ -e "$CUDA/lib/$so" ]] || { echo "check-cuda: $CUDA/lib/$so missing" >&2; exit 1; }
  ln -sfn "$so" "$CUDA/lib/${so%.so.*}.so"
done

# Stub libcuda: one function per driver entry point that cudarc's (locked) bindings declare.
cudarc_manifest=$(cargo metadata --format-version 1 --features cuda | "$PYTHON" -c '
import json, sys
m = json.load(sys.stdin)
print(next(p["manifest_path"] for p in m["packages"] if p["name"] == "cudarc"))')
stub_dir="$CUDA/lib/stubs"
mkdir -p "$stub_dir"
"$PYTHON" - "$(dirname "$cudarc_manifest")/src/driver/sys/mod.rs" >"$stub_dir/libcuda-stub.c.new" <<'EOF'
import re, sys
names = sorted(set(re.findall(r"pub unsafe fn (cu[A-Za-z0-9_]+)\s*\(", open(sys.argv[1]).read())))
assert len(names) > 100, "found too few cu* functions in " + sys.argv[1]
print("/* Link-time stand-in for the NVIDIA driver's libcuda.so.1 (generated by scripts/check-cuda.sh")
print("   from " + sys.argv[1] + "). Every entry point returns CUDA_ERROR_STUB_LIBRARY (34). */")
for n in names:
    print("int %s(void) { return 34; }" % n)
EOF
if [[ -f "$stub_dir/libcuda.so" ]] && cmp -s "$stub_dir/libcuda-stub.c.new" "$stub_dir/libcuda-stub.c"; then
  rm "$stub_dir/libcuda-stub.c.new"
else
  mv "$stub_dir/libcuda-stub.c.new" "$stub_dir/libcuda-stub.c"
  cc -shared -fPIC -O0 -fno-builtin -w -Wl,-soname,libcuda.so.1 \
    -o "$stub_dir/libcuda.so" "$stub_dir/libcuda-stub.c"
  ln -sfn libcuda.so "$stub_dir/libcuda.so.1"
  echo "check-cuda: built link stub $stub_dir/libcuda.so"
fi

# --- 3. build --------------------------------------------------------------------------------
"$NVCC" --version | tail -n 2
echo "check-cuda: CUDA_HOME=$CUDA_HOME CUDA_COMPUTE_CAP=$CUDA_COMPUTE_CAP; cargo build --release --features cuda"
start=$(date +%s)
cargo build --release --features cuda
echo "check-cuda: build took $(( $(date +%s) - start )) s"

bin="$TARGET_DIR/release/cspr"
[[ -x "$bin" ]] || { echo "check-cuda: no binary at $bin" >&2; exit 1; }
echo "check-cuda: binary: $bin"
echo "check-cuda: run it where the NVIDIA driver (libcuda.so.1) is, with"
echo "            LD_LIBRARY_PATH=$CUDA/lib (or a folder with copies of libcudart.so.13"
echo "            libcublas.so.13 libcublasLt.so.13 libcurand.so.10 from there)"
echo "            here (no driver): LD_LIBRARY_PATH=$CUDA/lib:$stub_dir $bin --help"
