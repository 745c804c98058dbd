# physim factory: `make demo` runs the embedded default, `make test` runs the tests.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml | sha1sum | cut -c1-12)
PYTEST_ARGS ?=
# Python caches the bytecode of what it imports in the venv even where the environment turns that off:
# without it every worker and test process compiles torch's modules anew (~6 s of CPU a process)
unexport PYTHONDONTWRITEBYTECODE
# four test processes on this 2-core kind (tests wait on sockets, subprocesses and leases much of the time), a module to each at a time: its fixtures made once
TEST_JOBS ?= -n 4 --dist loadscope
# Blender as a Python module (bpy) for the cycles render backend: an interpreter of its own, since
# bpy pins numpy < 2 and the project's venv has numpy 2; workers drive it as a child process
CYCLES_VENV ?= .venv-cycles
BPY        := bpy==5.0.1
CYCLES_STAMP := $(CYCLES_VENV)/.installed-$(subst ==,-,$(BPY))
# Ultralytics' own YOLO dataset loader, for the YOLO export's test only (not a dependency: its
# requirements would move the project's torch and OpenCV): the few packages its loader imports,
# unpacked beside the project without their dependencies; the test runs it with the venv's torch
ULTRA_DIR  ?= .ultralytics
ULTRA_PKGS := ultralytics==8.4.190 pyyaml==6.0.5 matplotlib==3.11.2 contourpy==1.3.3 cycler==0.12.1 fonttools==4.69.1 \
              kiwisolver==1.5.1 pyparsing==3.3.4 python-dateutil==4.0.0 six==1.17.0 psutil==7.2.2
ULTRA_STAMP := $(ULTRA_DIR)/.installed-$(shell echo '$(ULTRA_PKGS)' | sha1sum | cut -c1-12)

.PHONY: setup demo test bench schemas check-schemas lint clean

# the two interpreters install side by side (mostly unpacking wheels from disk)
setup:
	@$(MAKE) --no-print-directory -j2 $(STAMP) $(CYCLES_STAMP)
	@$(MAKE) --no-print-directory $(ULTRA_STAMP)

$(ULTRA_STAMP): $(STAMP)
	@rm -rf $(ULTRA_DIR)
	$(PY) -m pip install -q --no-compile --no-deps --target $(ULTRA_DIR) $(ULTRA_PKGS) \
	  || (rm -rf $(ULTRA_DIR); echo "could not install Ultralytics into $(ULTRA_DIR); the YOLO export's Ultralytics test will skip")
	@test ! -d $(ULTRA_DIR) || touch $@

$(CYCLES_STAMP):
	@test -x $(CYCLES_VENV)/bin/python || python3 -m venv $(CYCLES_VENV)
	@# bpy 5.0 is built for CPython 3.11 only
	$(CYCLES_VENV)/bin/python -m pip install -q --no-compile '$(BPY)' \
	  || (echo "could not install $(BPY) into $(CYCLES_VENV) (it needs CPython 3.11); the cycles backend will not run"; exit 1)
	@rm -f $(CYCLES_VENV)/.installed-*
	@touch $@

$(STAMP): pyproject.toml
	@if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0; then \
	  echo "installing libusb-1.0-0 (needed by open3d)"; \
	  (apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || (apt-get update -q >/dev/null 2>&1 && apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1)) \
	    || echo "warning: could not install libusb-1.0-0; open3d will not import"; \
	fi
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip >/dev/null
	@# --no-compile: Python compiles the modules it imports when it first imports them, not all of torch's files at install (set-up time: docs/results/benchmarks.md)
	$(PY) -m pip install -q --no-compile -e '.[dev,ml]'
	@rm -f $(VENV)/.installed-*
	@touch $@

demo: setup
	$(VENV)/bin/factory up --config examples/tabletop.toml --workers 2 --runs runs/

test: setup check-schemas
	$(PY) -m pytest -q $(TEST_JOBS) tests/unit tests/integration tests/e2e $(PYTEST_ARGS)

bench: setup
	$(PY) tests/bench/bench_scenes.py
	$(PY) tests/bench/bench_factory.py
	$(PY) tests/bench/bench_jobs.py
	$(PY) tests/bench/bench_fleet.py
	$(PY) tests/bench/bench_train.py

schemas: setup
	$(PY) -m grpc_tools.protoc -Ischemas --python_out=schemas --pyi_out=schemas schemas/physim.proto schemas/store.proto

# The generated Python must match the .proto files.
check-schemas: setup
	@tmp=$$(mktemp -d) && $(PY) -m grpc_tools.protoc -Ischemas --python_out=$$tmp --pyi_out=$$tmp schemas/physim.proto schemas/store.proto \
	  && diff -q $$tmp/physim_pb2.py schemas/physim_pb2.py && diff -q $$tmp/physim_pb2.pyi schemas/physim_pb2.pyi \
	  && diff -q $$tmp/store_pb2.py schemas/store_pb2.py && diff -q $$tmp/store_pb2.pyi schemas/store_pb2.pyi \
	  && echo "schemas are current" ; rc=$$?; rm -rf $$tmp; exit $$rc

lint: setup
	$(VENV)/bin/ruff check factory tests

clean:
	rm -rf runs .cache
