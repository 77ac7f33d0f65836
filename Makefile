# The two commands a newcomer runs on a fresh clone (README.md):
#   make demo   create .venv, install mvcap, run the main job on the bundled sample
#   make test   install the test extras and run the test suite (what .ci/run runs)
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test lint clean

$(BIN)/mvcap: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e .
	touch $@

MEDIAPIPE := mediapipe==1.2.3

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
	@# Re-simulate the bundled sample from its documented command line and check it is bit-identical.
	$(BIN)/mvcap simulate -o runs/resimulated/demo.mcap --frames 360 --fps 30 --seed 0 --images \
		--rig calib/sample_rig_truth.yaml
	cmp runs/resimulated/demo.mcap sample_logs/demo.mcap && echo "demo: re-simulated session is bit-identical"

test: $(VENV)/.test-extras
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

clean:
	rm -rf runs .pytest_cache .ruff_cache
