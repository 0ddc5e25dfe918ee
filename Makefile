# Two entry points (see README.md): `make serve` and `make test`. Both set up what they need.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
SAMPLE ?= sample_logs/forest_loop.mcap
APT_PACKAGES := libusb-1.0-0 libgomp1 libgl1 chromium

.PHONY: serve test typecheck bench system venv lint

# Debian packages: Open3D needs libusb/libgomp/libGL, the browser tests need Chromium.
system:
	@missing=""; for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing >/dev/null; \
	fi

$(BIN)/mapreview: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	@touch $@

venv: system $(BIN)/mapreview

serve: venv
	$(BIN)/mapreview serve $(SAMPLE)

# mypy (--strict, configured in pyproject.toml) and then the tests; both run, either failing fails.
test: venv
	@$(BIN)/python -m mypy; m=$$?; $(BIN)/python -m pytest -q -ra; p=$$?; \
	if [ $$m -ne 0 ]; then echo "mypy found type errors (above)"; fi; exit $$(( m || p ))

typecheck: venv
	$(BIN)/python -m mypy

bench: venv
	for b in bench/bench_*.py; do $(BIN)/python -m bench.$$(basename $$b .py) || exit 1; done

lint: venv
	$(BIN)/ruff check mapreview tests bench
