#!/usr/bin/env bash
# The wheel smoke test (.ci/wheel_smoke.sh) on every supported CPython this machine has (README, "Python"):
# every command on the first, the core ones (--quick) on the others.
set -euo pipefail
cd "$(dirname "$0")/.."
found=0
# A pythonX.Y on PATH that runs, else one that pyenv installed (its shims may not be active).
find_python() {
    local candidate
    for candidate in "$(command -v "python$1" || true)" "${PYENV_ROOT:-$HOME/.pyenv}"/versions/"$1".*/bin/"python$1"; do
        if [ -n "$candidate" ] && [ -x "$candidate" ] && "$candidate" -c 'import venv' 2>/dev/null; then
            echo "$candidate"
            return
        fi
    done
}
for version in 3.11 3.12 3.13; do
    python=$(find_python "$version")
    if [ -n "$python" ]; then
        found=$((found + 1))
        echo "wheel smoke test on $("$python" --version)"
        # Every command on the first Python found, the core commands on the others (CI's 15 minutes).
        .ci/wheel_smoke.sh "$python" "$([ "$found" -gt 1 ] && echo --quick)"
    else
        echo "wheel smoke test: python$version not found here: skipped"
    fi
done
[ "$found" -gt 0 ]
