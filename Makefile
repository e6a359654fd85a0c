# Two commands do all the set-up on a machine with only python3:
#   make demo   create .venv, install uavq, train sessions/demo on the simulator, show what it learned
#   make test   create .venv, install uavq with its test tools, run the whole test suite
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.uavq-installed

.PHONY: install demo test test-fast bench bench-ab sitl-fit sitl-team clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --upgrade pip
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/uavq init demo --force
	$(BIN)/uavq train-episode demo --until-converged --quiet
	$(BIN)/uavq status demo
	$(BIN)/uavq show-q demo --format policy
	$(BIN)/uavq fly-policy demo

# The suite runs on $(WORKERS) pytest-xdist workers: each firmware's SITL tests are one group (one worker, one
# shared vehicle; tests/sitl.py) flying beside the rest, which the other workers share out. Five workers on 2
# cores: the mavsim and SITL tests mostly wait on their vehicles' clocks, so more workers than cores overlap
# them (four took 265 s against three's 295 s on 2026-12-23; on 2026-12-25 five took 316-368 s over five runs,
# median 347 s, and four 340-369 s over four, median 364 s: the machine's noise is as large). The 15 slowest
# tests are printed at the end, so a slow one shows where it was added; -rs prints every skipped test's reason
# (without the firmware: which variable to set). Test files live on /dev/shm when there is one (tests/conftest.py;
# UAVQ_TEST_TMP=DIR to move them). Without the firmware the suite takes about 240 s (README).
WORKERS ?= 5
PYTEST  := $(BIN)/python -m pytest -n $(WORKERS) --dist loadgroup --durations=15 -rs

test: $(STAMP)
	$(PYTEST)

# while working: everything but the tests that fly autopilots, mavsim or kill processes (70 s on 2 cores)
test-fast: $(STAMP)
	$(PYTEST) -m "not sitl and not mavlink and not crash"

bench: $(STAMP)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[bench]'
	$(BIN)/python bench/run.py docs/benchmarks.md

# the bench's ratios for an older revision and HEAD in one run, interleaved (a refactor's "no ratio worse"):
# make bench-ab OLD=4621a57
OLD ?= HEAD~1
bench-ab: $(STAMP)
	rm -rf build/ab && mkdir -p build/ab/old build/ab/new
	git archive $(OLD) | tar -x -C build/ab/old
	git archive HEAD | tar -x -C build/ab/new
	$(BIN)/python bench/ab_trees.py build/ab/old build/ab/new --labels "$$(git rev-parse --short $(OLD)),$$(git rev-parse --short HEAD)" > docs/benchmarks-ab.md
	rm -rf build/ab

# flights on ArduCopter and PX4 SITL beside mavsim and the kinematic simulator (needs UAVQ_ARDUCOPTER_SITL
# and UAVQ_PX4_SITL, as the tests do)
sitl-fit: $(STAMP)
	$(BIN)/python bench/sitl_fit.py docs/sitl-fit.md

# a mixed team, PX4 SIH + ArduCopter SITL, learning one room side by side (docs/teams.md): too long for the
# suite's PX4 lane, so run here; the firmware from UAVQ_ARDUCOPTER_SITL / UAVQ_PX4_SITL, else ../shared/sitl
SITL_DIR ?= $(abspath ..)/shared/sitl
sitl-team: $(STAMP)
	UAVQ_SITL_TEAM=1 UAVQ_ARDUCOPTER_SITL=$${UAVQ_ARDUCOPTER_SITL:-$(SITL_DIR)/arducopter} \
	  UAVQ_ARDUCOPTER_PARM=$${UAVQ_ARDUCOPTER_PARM:-$(SITL_DIR)/copter.parm} \
	  UAVQ_PX4_SITL=$${UAVQ_PX4_SITL:-$(SITL_DIR)/px4-sitl.tar.gz} \
	  $(BIN)/python -m pytest -n 0 -s -rs -p no:cacheprovider tests/test_sitl_team.py

clean:
	rm -rf $(VENV) build *.egg-info
