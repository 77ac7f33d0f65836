# The two commands a newcomer runs on a fresh clone (README.md):
#   make demo   create .venv, install mvcap, run the main job on the bundled sample
#   make test   install the test extras and run the test suite (what .ci/run runs)
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo sample-check test clean

$(BIN)/mvcap: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e .
	touch $@

MEDIAPIPE := mediapipe==1.2.3

# Cross-machine tolerances of a session, per quantity (README, "Same input, same numbers"): pixels, metres,
# quaternion components and radians, and images by their decoded pixels (mean |difference| in levels).
SAMPLE_TOLERANCES := --atol '/*/keypoints2d=1e-3' --atol '/truth/*/keypoints2d=1e-3' \
	--atol '/truth/keypoints3d=1e-6' --atol '/truth/hand_state=1e-6' --atol '/tf=1e-6' \
	--atol '/*/calibration=1e-6' --image-tolerance 0.005

# The tests run the MediaPipe detector on real video: the extra, mediapipe without its GUI-OpenCV dependency
# (docs/detector.md), and the hand model built from the mediapipe 0.10.21 wheel (`mvcap models fetch`).
$(VENV)/.test-extras: $(BIN)/mvcap
	$(BIN)/python -m pip install --quiet -e '.[test,mediapipe]'
	$(BIN)/python -m pip install --quiet --no-deps $(MEDIAPIPE)
	$(BIN)/mvcap models fetch
	touch $@

demo: $(BIN)/mvcap
	$(BIN)/mvcap info sample_logs/demo.mcap
	$(BIN)/mvcap calibrate calib/boards -o runs/calib/rig.yaml
	$(BIN)/mvcap process sample_logs/demo.mcap --calib runs/calib/rig.yaml -o runs/demo
	@echo "demo: open runs/demo/run.mcap in Foxglove or Lichtblick with runs/demo/layout.json (README)"
	$(MAKE) --no-print-directory sample-check

# Re-simulate the bundled sample from its documented command line and compare it with the bundled file within the
# cross-machine tolerances of README ("Same input, same numbers"): bit-identical only on the machine that made it,
# equal within these tolerances on any other.
sample-check: $(BIN)/mvcap
	$(BIN)/mvcap simulate -o runs/resimulated/demo.mcap --frames 360 --fps 30 --seed 0 --images \
		--rig calib/sample_rig_truth.yaml
	$(BIN)/mvcap diff runs/resimulated/demo.mcap sample_logs/demo.mcap $(SAMPLE_TOLERANCES)
	@echo "sample-check: the re-simulated session equals the bundled one within the cross-machine tolerances"

# The suite, then what must hold on a machine we have never seen: the suite and the sample check again with the
# numeric libraries on other SIMD kernels (../shared/tools/other-cpu, where it exists), and a real install (the
# wheel in a fresh venv outside the checkout, on every supported CPython found here).
test: $(VENV)/.test-extras
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n 2
	.ci/other_cpu.sh $(BIN)/python
	.ci/wheel_smoke_all.sh

clean:
	rm -rf runs .pytest_cache .ruff_cache
