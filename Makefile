# Two entry points for a fresh machine: `make demo` (the simulated flight) and `make test`.
# Each sets up what it needs: the Debian packages, a virtual environment in .venv, the Python packages.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
APT_PKGS := mosquitto systemd valgrind socat

.PHONY: demo test test-fast lint deps sysdeps table mutation soak clean

sysdeps:
	@missing=""; for p in $(APT_PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $$missing; \
	fi

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

deps: $(STAMP)

demo: sysdeps deps
	$(BIN)/python -m svt_sim.demo

test: sysdeps deps
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/python -m pytest -n 2 --dist loadgroup -m 'not soak'
	$(BIN)/python -m pytest -m soak

test-fast: deps
	$(BIN)/python -m pytest -m 'not slow and not integration'

lint: deps
	$(BIN)/ruff check . && $(BIN)/mypy

# Planted bugs in the flight-critical modules (docs/testing.md); MODULES=companion/core/safety.py ... for a few.
MODULES ?=
MUTATION_JOBS ?= 2
mutation: deps
	nice -n 10 $(BIN)/python tools/mutation.py --jobs $(MUTATION_JOBS) $(MODULES)

table: deps
	$(BIN)/svt-sim table --runs 4 --out results

# the fault campaign of the README: an hour of the full stack under seeded, combined faults (runs as root: Nice=-5)
soak: sysdeps deps
	rm -rf out/soak
	$(BIN)/svt-bench soak --minutes 60 --seed 0 --out out/soak

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache mutants
