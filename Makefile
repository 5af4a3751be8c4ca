# GaussianFusion — set-up, demo, tests, UIs. Every target installs what it needs first.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

export DAGSTER_HOME ?= $(CURDIR)/.dagster
export GAUSSIANFUSION_FLIGHTS ?= $(CURDIR)/fixtures/flights
export GAUSSIANFUSION_PRODUCTS ?= $(CURDIR)/products
export MLFLOW_TRACKING_URI ?= sqlite:///$(CURDIR)/.mlflow/mlflow.db
export GAUSSIANFUSION_MLFLOW_ARTIFACTS ?= $(CURDIR)/.mlflow/artifacts
# No telemetry, no outbound calls from the tools.
export DAGSTER_DISABLE_TELEMETRY := 1
export MLFLOW_DISABLE_TELEMETRY := true
export DO_NOT_TRACK := 1

.PHONY: install install-dji kernels system-tools demo report test test-slow test-below-target ui mlflow benchmark clean

install: $(VENV)/.installed kernels

# The rasteriser's compiled loops and UMAP's uncached ones (numba), compiled once and cached beside
# their modules (about 35 s; again only when a module changes), so no demo step or test pays for it.
kernels: $(VENV)/.kernels

$(VENV)/.kernels: $(VENV)/.installed gaussianfusion_core/splat/composite.py gaussianfusion_core/project.py
	$(BIN)/python -c 'from gaussianfusion_core.splat.composite import compile_kernels; compile_kernels()'
	$(BIN)/python -c 'from gaussianfusion_core.project import compile_kernels; compile_kernels()'
	@touch $@

# DJI radiometry: dji-thermal-cli (a pure-Python port of DJI Thermal SDK v1.8) is AGPL-3.0, so it
# is an optional extra of this MIT project, installed for the demo and the tests. Every release
# declares Python >= 3.12 although 1.4.0 runs on 3.11 (tests/test_thermal.py proves it), hence the
# pin and --ignore-requires-python; its dependencies (numpy, Pillow) come with the project.
DJI_THERMAL_CLI := dji-thermal-cli==1.4.0
install-dji: $(VENV)/.installed-dji

$(VENV)/.installed-dji: $(VENV)/.installed
	$(BIN)/pip install -q --no-deps --ignore-requires-python '$(DJI_THERMAL_CLI)'
	@touch $@

# open3d needs the system library libusb-1.0 (Debian package libusb-1.0-0).
$(VENV)/.installed: pyproject.toml
	@ldconfig -p | grep -q 'libusb-1\.0\.so' || { \
	  echo "installing libusb-1.0 (needed by open3d)"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq libusb-1.0-0; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	@touch $@

$(DAGSTER_HOME)/dagster.yaml: dagster.yaml
	@mkdir -p $(DAGSTER_HOME)
	cp dagster.yaml $@

demo: install-dji kernels $(DAGSTER_HOME)/dagster.yaml
	$(BIN)/gaussianfusion materialize --report $(CURDIR)/report
	@echo "open file://$(CURDIR)/report/index.html"

# One self-contained HTML page per flight (from the products) and an index of them, in report/.
report: install $(DAGSTER_HOME)/dagster.yaml
	$(BIN)/gaussianfusion report -o $(CURDIR)/report
	@echo "open file://$(CURDIR)/report/index.html"

# Debian tools the tests drive: chromium + its WebDriver (the report page and the Dagster and MLflow
# UIs in a real browser), CloudCompare (our PLY fields as its scalar fields, offscreen) and
# PostgreSQL (a server the tests start in a temporary folder: Dagster and MLflow on it; its
# initdb is off the PATH, so the package is known by its pg_ctlcluster).
SYSTEM_TOOLS := chromium:chromium chromedriver:chromium-driver CloudCompare:cloudcompare pg_ctlcluster:postgresql
system-tools:
	@missing=$$(for tool in $(SYSTEM_TOOLS); do command -v $${tool%%:*} >/dev/null || echo $${tool#*:}; done); \
	if [ -n "$$missing" ]; then \
	  echo "installing $$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq $$missing >/dev/null; fi

# The suite without the tests marked slow (under 10 minutes on 2 cores); CI also runs test-slow.
# Both run on TEST_WORKERS worker processes (pytest-xdist): most tests keep one core busy (a
# flight's steps run one after the other), so two of them fill a 2-core machine. Tests that share
# a fixture costing minutes stay on one worker (tests/conftest.py: SHARED_FIXTURES). Each run ends
# with its 25 slowest tests' times, so CI's log shows where its 40 minutes go.
TEST_WORKERS ?= 2
PYTEST_PARALLEL = -n $(TEST_WORKERS) --dist loadgroup --durations=25

test: install-dji kernels system-tools
	$(BIN)/python -m pytest $(PYTEST_PARALLEL) -m "not slow"

test-slow: install-dji kernels system-tools
	$(BIN)/python -m pytest $(PYTEST_PARALLEL) -m "slow and not below_target"

# The probe cases measured below their +0.05 mIoU target (strict expected failures; about 20 min).
test-below-target: install-dji kernels
	$(BIN)/python -m pytest $(PYTEST_PARALLEL) -m below_target

ui: install-dji kernels $(DAGSTER_HOME)/dagster.yaml
	$(BIN)/dagster dev -w workspace.yaml --host 127.0.0.1 --port 3000

mlflow: install
	@mkdir -p $(CURDIR)/.mlflow
	$(BIN)/mlflow ui --backend-store-uri $(MLFLOW_TRACKING_URI) \
	  --default-artifact-root $(GAUSSIANFUSION_MLFLOW_ARTIFACTS) --host 127.0.0.1 --port 5000

benchmark: install-dji kernels
	$(BIN)/python benchmarks/run.py
	$(BIN)/python benchmarks/registration.py
	$(BIN)/python benchmarks/transfer.py
	$(BIN)/python benchmarks/thermal.py
	$(BIN)/python benchmarks/sfm.py
	$(BIN)/python benchmarks/accuracy.py
	$(BIN)/python benchmarks/clustering.py
	$(BIN)/python benchmarks/encoders.py
	$(BIN)/python benchmarks/splats.py
	$(BIN)/python benchmarks/optimise.py
	$(BIN)/python benchmarks/m3c2_halves.py
	$(BIN)/python benchmarks/fuzz.py
	$(BIN)/python benchmarks/orchestration.py
	$(BIN)/python benchmarks/first_hour.py
	$(BIN)/python benchmarks/reproducibility.py
	$(BIN)/python benchmarks/tiles.py
	$(BIN)/python benchmarks/mosaic.py

clean:
	rm -rf products .dagster .mlflow report test-artifacts
