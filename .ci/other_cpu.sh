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
# Every test that compares numbers with committed files or reference values (the sample session and rig, the
# sample boards' truth, the real data in ../shared/data, SOURCE.md's references), and those whose numbers depend
# most on rounding (optimisers, robust estimators, arccos); test_cross_machine.py already compares the two CPUs.
REFERENCE_TESTS=(
    tests/test_simulate.py tests/test_calibrate.py tests/test_calib_import.py tests/test_bundle.py
    tests/test_board_render.py tests/test_real_video.py tests/test_detector.py tests/test_solve.py
    tests/test_ik.py tests/test_ik_ga.py tests/test_pose.py tests/test_pose_lms.py tests/test_rigid.py
    tests/test_triangulation.py tests/test_triangulation_robust.py tests/test_camera.py tests/test_hand.py
    tests/test_objective.py tests/test_cli.py tests/test_opencv_guards.py
)
echo "other-cpu: the tests that compare numbers with committed or reference values, with older SIMD kernels"
"$OTHER_CPU" "$1" -m pytest -q -p no:cacheprovider -n 2 "${REFERENCE_TESTS[@]}"
echo "other-cpu: the sample check with older SIMD kernels"
"$OTHER_CPU" make --no-print-directory sample-check
