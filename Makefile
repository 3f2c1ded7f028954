# The two commands: `make demo` and `make test`. Each builds .venv when it is
# missing or older than pyproject.toml, then runs.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.posekit-stamp

.PHONY: demo test bench venv clean-venv

venv: $(STAMP)

$(STAMP): pyproject.toml Makefile
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,ray,pathtrace]'
	$(BIN)/python -c "import posekit._open3d as o; o.open3d()"
	# The PPF kernels compile into numba's cache once here (about 30 s), not inside the first run's time.
	$(BIN)/python -c "from posekit.plugins.pose.ppf.kernels import warm_kernels; warm_kernels()"
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/posekit demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python -m pytest tests/benchmarks --benchmark-only --benchmark-columns=min,mean,median,rounds -q -s

clean-venv:
	rm -rf $(VENV)
