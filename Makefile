# slamlab: two commands do all set-up on a fresh Debian machine with Python 3.11.
#   make run   — create .venv if missing, run the main job (configs/jobs/main.yaml), print the index page path
#   make test  — create .venv if missing, run the whole test suite
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# Data root for the tests and real-data configs (README: "Data root").
SLAMLAB_DATA ?= $(abspath ../shared/data)
export SLAMLAB_DATA

.PHONY: run test test-fast bench venv sysdeps browserdeps clean

venv: $(STAMP)

# open3d needs libusb-1.0-0 at import time; install it when missing and we are root.
sysdeps:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  if [ "$$(id -u)" = "0" ]; then \
	    (apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || (apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null)); \
	  else echo "warning: libusb-1.0-0 missing and not root: open3d will not import (apt-get install libusb-1.0-0)"; fi; \
	fi

# The report browser test needs headless Chromium + chromedriver (Debian packages); root installs them
# (apt-get update first when the package lists are empty, as on a fresh machine). Without them the browser
# test is skipped, or fails under SLAMLAB_REQUIRE_DATA=1 (.ci/run).
browserdeps:
	@if ! command -v chromium >/dev/null 2>&1 || ! command -v chromedriver >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = "0" ]; then \
	    (DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium chromium-driver >/dev/null 2>&1 \
	      || (apt-get update -q >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium chromium-driver >/dev/null)) \
	      || echo "warning: could not install chromium/chromium-driver: the browser test will be skipped (fail with SLAMLAB_REQUIRE_DATA=1)"; \
	  else echo "warning: chromium/chromium-driver missing and not root: the browser test will be skipped (fail with SLAMLAB_REQUIRE_DATA=1)"; fi; \
	fi; \
	command -v chromium >/dev/null 2>&1 && command -v chromedriver >/dev/null 2>&1 && echo "browserdeps: $$(command -v chromium), $$(command -v chromedriver)" || true

$(STAMP): pyproject.toml | sysdeps
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	@# open3d-cpu replaces a full open3d build of an older venv (both install the module open3d)
	@if [ "$$(uname -sm)" = "Linux x86_64" ] && $(PY) -m pip show -q open3d >/dev/null 2>&1; then \
	  echo "replacing open3d with open3d-cpu"; $(PY) -m pip uninstall -y -q open3d; fi
	$(PY) -m pip install -q -e '.[test,sweep]'
	@touch $(STAMP)

# Main job (configs/jobs/main.yaml): planar (simulator Monte Carlo, Victoria Park), RGB-D (a rendered synthetic
# sequence: VO, pose graph with loop closure, the Open3D peer), visual-inertial (simulator) and the sphere2500
# pose graph (our Gauss-Newton vs GTSAM); needs nothing from ../shared. Prints the time of each part and ends
# with one index page, results/main/index.html (an earlier results/main is moved aside, never deleted).
run: sysdeps $(STAMP)
	$(VENV)/bin/slamlab main configs/jobs/main.yaml --out results/main --force

test: sysdeps browserdeps $(STAMP)
	$(VENV)/bin/pytest -q

test-fast: sysdeps browserdeps $(STAMP)
	$(VENV)/bin/pytest -q -m "not slow"

bench: sysdeps $(STAMP)
	@for b in bench/*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache
