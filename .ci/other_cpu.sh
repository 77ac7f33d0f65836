#!/usr/bin/env bash
# The test suite and the sample check as if on another CPU (older SIMD kernels in OpenBLAS, numpy, OpenCV and
# numba: floats differ in their last bits, as between two machines). Usage: .ci/other_cpu.sh VENV_PYTHON
set -euo pipefail
cd "$(dirname "$0")/.."
OTHER_CPU=../shared/tools/other-cpu/run
if [ ! -x "$OTHER_CPU" ]; then
    echo "other-cpu: skipped: $OTHER_CPU is absent (it comes with the project's shared tools, not with a clone)"
    exit 0
fi
echo "other-cpu: the test suite with older SIMD kernels"
"$OTHER_CPU" "$1" -m pytest -q -p no:cacheprovider
echo "other-cpu: the sample check with older SIMD kernels"
"$OTHER_CPU" make --no-print-directory sample-check
