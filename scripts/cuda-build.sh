#!/usr/bin/env bash
# Builds gidseg with the `cuda` feature on a machine without a GPU or a CUDA install: nvcc, the CUDA
# headers and the CUDA libraries come from NVIDIA's PyPI wheels (CUDA 13.0) in a local venv, and the
# kernels are compiled for CUDA_COMPUTE_CAP (default 90: H100 / H200; 80 for A100, 89 for L4 / L40).
#
#   scripts/cuda-build.sh [cargo build arguments...]
#
# The venv goes to target/cuda-venv (GIDSEG_CUDA_VENV), the build to target/cuda (CARGO_TARGET_DIR), so
# that the CPU build in target/release is left as it is. The binary: target/cuda/release/gidseg. At run
# time it loads libcuda (the NVIDIA driver) and the wheels' libraries; `scripts/cuda-build.sh --env`
# prints the LD_LIBRARY_PATH line that finds the latter.
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${GIDSEG_CUDA_VENV:-target/cuda-venv}"
# One CUDA release for every part: nvcc's ptxas refuses the PTX of a newer nvvm.
wheels=(
  "nvidia-cuda-nvcc==13.0.*" "nvidia-nvvm==13.0.*" "nvidia-cuda-crt==13.0.*" "nvidia-cuda-cccl==13.0.*"
  "nvidia-cuda-runtime==13.0.*" "nvidia-cuda-nvrtc==13.0.*" "nvidia-cublas==13.0.*" "nvidia-curand==10.4.*"
)
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
"$venv/bin/pip" install -q --disable-pip-version-check "${wheels[@]}"
cuda="$("$venv/bin/python" -c 'import nvidia, os; print(os.path.join(list(nvidia.__path__)[0], "cu13"))')"
if [ ! -x "$cuda/bin/nvcc" ]; then
  echo "cuda-build: no nvcc in $cuda after installing the wheels" >&2
  exit 1
fi
if [ "${1:-}" = "--env" ]; then
  echo "export LD_LIBRARY_PATH=$cuda/lib\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
  exit 0
fi
# Linking: the wheels ship versioned libraries only (libcudart.so.13), and libcuda comes with the
# NVIDIA driver, which a machine without a GPU lacks. Unversioned links, and a stub libcuda.so (every
# driver function that cudarc names, returning CUDA_ERROR_UNKNOWN, soname libcuda.so.1: what the CUDA
# toolkit's lib64/stubs holds) let the binary link; at run time the driver's own libcuda.so.1 is loaded.
for lib in cudart.so.13 cublas.so.13 cublasLt.so.13 curand.so.10 nvrtc.so.13; do
  ln -sf "lib$lib" "$cuda/lib/lib${lib%.so.*}.so"
done
export PATH="$cuda/bin:$PATH" CUDA_ROOT="$cuda" CUDA_PATH="$cuda" CUDA_HOME="$cuda"
export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-90}"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target/cuda}"
"$cuda/bin/nvcc" --version | tail -1
if [ ! -e "$cuda/lib/libcuda.so" ]; then
  # The driver API that cudarc declares: compile everything (the link fails without libcuda), then
  # read the undefined cu* symbols of cudarc's rlib.
  cargo build --release -p gidseg --features cuda "$@" 2>/dev/null || true
  stub="$(mktemp -d)"
  nm --undefined-only "$CARGO_TARGET_DIR"/release/deps/libcudarc-*.rlib 2>/dev/null | awk '{print $2}' |
    grep -E '^cu[A-Z]' | sort -u | awk '{print "int " $1 "(void) { return 999; }"}' > "$stub/libcuda.c"
  if [ ! -s "$stub/libcuda.c" ]; then
    echo "cuda-build: found no driver symbols in cudarc's rlib" >&2
    exit 1
  fi
  cc -shared -fPIC -Wl,-soname,libcuda.so.1 -o "$cuda/lib/libcuda.so" "$stub/libcuda.c"
  rm -rf "$stub"
fi
cargo build --release -p gidseg --features cuda "$@"
echo "cuda-build: $CARGO_TARGET_DIR/release/gidseg (kernels for compute capability $CUDA_COMPUTE_CAP)"
