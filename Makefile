# One way to set up and run everything. `make demo` installs softpipe into .venv (with the
# Debian libraries ORB-SLAM3 and the report test need) and runs the pipeline on the demo trial;
# `make test` runs the test suite.
VENV    ?= .venv
PYTHON  ?= python3
BIN     := $(VENV)/bin
APT_PKGS := libgl1 libegl1 libopengl0 libsm6 libice6 libx11-6 libxext6 chromium

.PHONY: demo install system-deps test lint bench clean-outputs

demo: install
	PATH="$(CURDIR)/$(BIN):$$PATH" $(BIN)/dvc repro
	@echo "report: $(CURDIR)/reports/index.html"

install: system-deps $(BIN)/softpipe

$(BIN)/softpipe: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[all]'
	touch $(BIN)/softpipe

# Installs only what is missing; needs root (or sudo) and apt-get. Skipped elsewhere with a note.
system-deps:
	@missing=""; for p in $(APT_PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -z "$$missing" ]; then exit 0; fi; \
	if ! command -v apt-get >/dev/null; then echo "note: install$$missing with your package manager"; exit 0; fi; \
	SUDO=""; [ "$$(id -u)" -ne 0 ] && SUDO=sudo; \
	echo "installing Debian packages:$$missing"; \
	$$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $$missing >/dev/null

test: install
	$(BIN)/pytest -q

lint:
	$(BIN)/ruff check pipeline tests benchmarks
	$(BIN)/ruff format --check pipeline tests benchmarks
	$(BIN)/mypy

bench:
	$(BIN)/python benchmarks/run_all.py
