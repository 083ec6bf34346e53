# btms-hil - the two set-up commands of the README are `make demo` and `make test`.
# Everything is installed into ./.venv (its dependencies shared per pyproject.toml from ~/.cache/btms-hil);
# the VM for real SocketCAN is cached in ~/.cache/btms-hil/vm-<set-up hash> (BTMS_VM_CACHE).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python

.PHONY: install demo check test test-host test-vcan lint vm-setup bench bench-quick bench-hil-experiment clean

## the dependencies once per pyproject.toml in a venv outside the clone (launch_scripts/install-venv.sh;
## BTMS_DEPS_CACHE=none: all into .venv), the project itself editable into .venv
$(VENV)/.installed: pyproject.toml launch_scripts/install-venv.sh
	PYTHON=$(PYTHON) bash launch_scripts/install-venv.sh test,bench,secoc,fmi,mdf,campaign,diag,view

install: $(VENV)/.installed

## The main job: a short HIL demo on the embedded defaults, ending with its report.
demo: install
	$(PY) -m btms_hil.demo

## host test workers (pytest-xdist); the VM suite runs beside them on its own TCG thread
N ?= 2

## The inner loop (<= 2 min): lint and layering, then every host test not marked slow.
check: install
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q -m "not vcan and not slow" -n $(N) --dist loadfile -p no:cacheprovider

## The whole suite: lint and layering; the host tests (N workers) and, at the same time, the
## real-vcan0 tests (directly, or inside the VM; its output in .cache/test-vcan.log, printed after);
## then the quick benchmark. Fails if either suite fails.
test: install
	bash launch_scripts/test-deps.sh
	$(MAKE) --no-print-directory lint
	@mkdir -p .cache; \
	$(VCAN_RUN) > .cache/test-vcan.log 2>&1 & vm=$$!; \
	$(PY) -m pytest -q -m "not vcan" -n $(N) --dist loadfile -p no:cacheprovider; host=$$?; \
	wait $$vm; vcan=$$?; echo "--- real-vcan0 tests (.cache/test-vcan.log), exit $$vcan:"; \
	cat .cache/test-vcan.log; [ $$host = 0 ] && [ $$vcan = 0 ]
	$(MAKE) --no-print-directory bench-quick

## ruff (pyproject.toml) and the layering rules (banned imports in each package's .ruff.toml)
lint: install
	$(VENV)/bin/ruff check .

test-host: install
	$(PY) -m pytest -q -m "not vcan" -n $(N) --dist loadfile -p no:cacheprovider

vm-setup:
	bash launch_scripts/vm/setup.sh

## every vcan-marked test in one VM boot (python in the guest is ~20x slower: name the files); the
## time budget is 1800 s on the idle reference machine, scaled by this machine's speed now
## (a variable, not a sub-make, inside `test`: `make -n test` then prints it instead of running it)
VCAN_TESTS := $(shell grep -l 'mark.vcan' tests/test_*.py 2>/dev/null)
VCAN_RUN = launch_scripts/vm/pytest-vcan --timeout $$($(PY) tests/_shared.py 1800) -q --tb=short \
	-p no:cacheprovider --durations=10 $(VCAN_TESTS)
test-vcan: install
	$(VCAN_RUN)

## full benchmark + HIL figures into the committed JSON, then the README tables from it
bench: install
	$(PY) benchmarks/bench_nmpc.py --json benchmarks/results.json
	$(PY) benchmarks/hil_numbers.py --json benchmarks/hil_results.json
	$(PY) benchmarks/bench_netns.py --json benchmarks/netns_results.json
	$(PY) benchmarks/bench_plant.py --json benchmarks/plant_results.json --vm
	$(PY) benchmarks/render.py

## the thesis's HIL experiment (VM on a real vcan0 at 1x, host at speed; ~40 min), then the README table
bench-hil-experiment: install vm-setup
	$(PY) benchmarks/hil_experiment.py --json benchmarks/hil_experiment.json
	$(PY) benchmarks/render.py

bench-quick: install
	$(PY) benchmarks/bench_nmpc.py --quick
	$(PY) benchmarks/bench_plant.py --quick
	$(PY) benchmarks/bench_realtime.py --quick

clean:
	rm -rf $(VENV) .cache runs
