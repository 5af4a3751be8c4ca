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

.PHONY: install demo test test-slow ui mlflow benchmark clean

install: $(VENV)/.installed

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

demo: install $(DAGSTER_HOME)/dagster.yaml
	$(BIN)/gaussianfusion materialize

# The suite without the tests marked slow (under 10 minutes on 2 cores); CI also runs test-slow.
test: install
	$(BIN)/python -m pytest -m "not slow"

test-slow: install
	$(BIN)/python -m pytest -m slow

ui: install $(DAGSTER_HOME)/dagster.yaml
	$(BIN)/dagster dev -w workspace.yaml --host 127.0.0.1 --port 3000

mlflow: install
	@mkdir -p $(CURDIR)/.mlflow
	$(BIN)/mlflow ui --backend-store-uri $(MLFLOW_TRACKING_URI) \
	  --default-artifact-root $(GAUSSIANFUSION_MLFLOW_ARTIFACTS) --host 127.0.0.1 --port 5000

benchmark: install
	$(BIN)/python benchmarks/run.py
	$(BIN)/python benchmarks/registration.py
	$(BIN)/python benchmarks/transfer.py
	$(BIN)/python benchmarks/sfm.py
	$(BIN)/python benchmarks/accuracy.py
	$(BIN)/python benchmarks/clustering.py

clean:
	rm -rf products .dagster .mlflow
