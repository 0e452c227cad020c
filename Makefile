# All set-up from a machine that has only python3: `make demo` and `make test` create .venv,
# install torch (TORCH_SPEC, default the local CPU build torch==2.13.0) and the package.
PY ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
DEMO_OUT ?= runs/demo

.PHONY: setup demo test bench gpu-check clean

$(VENV)/.installed: pyproject.toml setup.py
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q "$(TORCH_SPEC)"
	$(BIN)/python -m pip install -q -e ".[test,compiled]"
	touch $@

setup: $(VENV)/.installed

demo: setup
	$(BIN)/visionpad demo --out $(DEMO_OUT)

test: setup
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q tests

bench: setup
	$(BIN)/python -m benchmarks.prep
	$(BIN)/python -m benchmarks.render

# On a CUDA machine: a venv that sees the machine's own CUDA build of torch, the package with gsplat, then every CUDA
# path at once (benchmarks/gpu_check.py; writes benchmarks/gpu_check.json and .md). Without a GPU: one line, exit 2.
gpu-check:
	$(PY) -m venv --system-site-packages .venv-gpu
	.venv-gpu/bin/python -m pip install -q -e ".[test,gsplat]"
	.venv-gpu/bin/python -m benchmarks.gpu_check

clean:
	rm -rf $(VENV) .venv-gpu runs build *.egg-info
