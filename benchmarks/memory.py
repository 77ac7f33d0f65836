"""Peak memory of `mvcap process` against session length: streaming means it must not grow with the frames.

Simulates sessions of increasing length (4 cameras, keypoints only), processes each in a fresh process with the
default pipeline and reports its peak resident memory (ru_maxrss). Run: ``python benchmarks/memory.py``;
prints a table and refreshes its section of benchmarks/results.md.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mvcap.sim.config import SimulationConfig
from mvcap.sim.simulate import simulate_session

from _report import machine, table, update_section

REPO = Path(__file__).resolve().parents[1]
LENGTHS = (300, 3000, 9000)

# The child's own peak is VmHWM of its address space. Not ru_maxrss: Linux carries that over exec from the
# forked parent, which here has just simulated the session and would be measured instead.
CHILD = """
import sys
from mvcap.pipeline.runner import load_pipeline, process_session
process_session(sys.argv[1], sys.argv[2], load_pipeline(sys.argv[3]), show_progress=False)
print(next(line.split()[1] for line in open("/proc/self/status") if line.startswith("VmHWM:")))
"""


def main() -> None:
    rows = []
    peaks = []
    with tempfile.TemporaryDirectory() as folder:
        for frames in LENGTHS:
            session = Path(folder) / f"s{frames}.mcap"
            simulate_session(session, SimulationConfig(n_frames=frames, seed=1, motion="smooth"))
            started = time.perf_counter()
            output = subprocess.run(
                [sys.executable, "-c", CHILD, str(session), str(Path(folder) / f"run{frames}"),
                 str(REPO / "pipelines" / "hand_multicam.yaml")],
                capture_output=True, text=True, check=True,
            ).stdout
            wall = time.perf_counter() - started
            peak_mb = int(output.strip().splitlines()[-1]) / 1024  # VmHWM is in KiB
            peaks.append(peak_mb)
            rows.append([f"{frames:,}", f"{frames / 30 / 60:.1f}", f"{session.stat().st_size / 1e6:.1f}",
                         f"{peak_mb:.0f}", f"{wall:.0f}"])
    growth = peaks[-1] / peaks[0]
    text = (
        "## Memory against session length (`benchmarks/memory.py`)\n\n"
        "Default pipeline, 4 cameras, keypoints only; peak RSS (VmHWM) of a fresh process per run. "
        f"Machine: {machine()}."
        "\n\n" + table(["frames", "minutes at 30 fps", "session MB", "peak RSS MB", "wall s"], rows)
        + f"\n\nPeak memory for {LENGTHS[-1] // LENGTHS[0]}x the frames: {growth:.2f}x. The runner streams the "
        "session in batches of 64 frames; the only whole-session state is the hand model's fixed-size length "
        "histograms.\n"
    )
    print(text)
    update_section("memory", text)


if __name__ == "__main__":
    main()
