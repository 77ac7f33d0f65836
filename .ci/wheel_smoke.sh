#!/usr/bin/env bash
# A real install, as a user gets it: build the sdist and the wheel, install the wheel into a fresh venv outside
# the checkout, and run every command from a temporary folder (issue 12). Usage: .ci/wheel_smoke.sh [PYTHON]
# [--quick]; --quick (the other Pythons in CI, for time) stops after simulate, info, process, replay and diff.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${1:-python3}
QUICK=${2:-}
CHECKOUT=$PWD
BEFORE=$(git status --porcelain --untracked-files=all 2>/dev/null || true)
WORK=$(mktemp -d "${TMPDIR:-/tmp}/mvcap-wheel.XXXXXX")
trap 'rm -rf "$WORK"' EXIT
"$PYTHON" -m venv "$WORK/build-env"
"$WORK/build-env/bin/python" -m pip install --quiet --upgrade pip build
"$WORK/build-env/bin/python" -m build --sdist --wheel --outdir "$WORK/dist" "$CHECKOUT" > "$WORK/build.log" 2>&1 || { cat "$WORK/build.log"; exit 1; }
ls "$WORK"/dist/mvcap-*.tar.gz "$WORK"/dist/mvcap-*.whl >/dev/null
# The sdist must hold what the wheel is built from (pipelines/ included).
tar -tzf "$WORK"/dist/mvcap-*.tar.gz > "$WORK/sdist.txt"
grep -q "/pipelines/hand_multicam.yaml" "$WORK/sdist.txt"
"$PYTHON" -m venv "$WORK/venv"
"$WORK/venv/bin/python" -m pip install --quiet --upgrade pip
"$WORK/venv/bin/python" -m pip install --quiet "$WORK"/dist/mvcap-*.whl
mkdir "$WORK/run" && cd "$WORK/run"
M="$WORK/venv/bin/mvcap"
set -x
"$M" --version
cp "$CHECKOUT/calib/sample_rig_truth.yaml" rig.yaml
"$M" simulate -o s.mcap --frames 20 --seed 1 --rig rig.yaml
"$M" info s.mcap
"$M" process s.mcap -o r
"$M" replay r/run.mcap --stage ik -o r2
"$M" diff r/run.mcap r2/run.mcap --topics '/solve/*' --atol 1e-9
if [ "$QUICK" = --quick ]; then
    set +x
    test -s r/hand.csv
    echo "wheel smoke test (quick): passed (sdist and wheel built; simulate, info, process, replay, diff)"
    exit 0
fi
"$M" simulate-boards boards --rig rig.yaml --poses 12 --seed 3
"$M" calibrate boards -o calib/rig.yaml --export-anipose anipose.toml
"$M" import calib anipose.toml --unit m -o imported.yaml
"$M" process s.mcap --calib imported.yaml -o r3
set +x
test -s r/hand.csv && test -s r3/hand.csv && test -s calib/rig.report.md
grep -q "20/20 frames solved" r3/run.log  # the calibration from the rendered boards serves the session
# Nothing was written into the checkout (the installed package does not use it).
[ "$BEFORE" = "$(cd "$CHECKOUT" && git status --porcelain --untracked-files=all 2>/dev/null || true)" ]
echo "wheel smoke test: passed (sdist and wheel built; simulate, info, process, replay, diff, simulate-boards, calibrate, import calib from an installed wheel)"
