# packcool: two commands do everything on a fresh machine.
#   make run    set up (if needed) and run the main job
#   make test   set up (if needed) and run the whole test suite (make test-core: the ROS-free tests)
# Both are idempotent: a second run reuses .venv and the built interfaces.

PYTHON ?= python3
VENV   := .venv
VPY    := $(VENV)/bin/python
PACKAGES := packcool_ros packcool_sim packcool_controller packcool_trainer packcool_bag
MSG_SOURCES := $(wildcard packcool_msgs/msg/*.msg packcool_msgs/srv/*.srv) packcool_msgs/CMakeLists.txt packcool_msgs/package.xml
SETUP_FILES := $(foreach p,$(PACKAGES),$(p)/setup.py $(p)/package.xml)

.PHONY: setup run test test-core lint bench bench-train clean

setup: $(VENV)/.deps-stamp $(VENV)/.msgs-stamp $(VENV)/.packages-stamp $(VENV)/.kernels-stamp

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)

$(VENV)/.deps-stamp: requirements.txt | $(VENV)/bin/python
	$(VPY) -m pip install --quiet --upgrade "pip>=24" "setuptools>=70,<80" wheel
	$(VPY) -m pip install --quiet -r requirements.txt
	touch $@

$(VENV)/.msgs-stamp: $(VENV)/.deps-stamp scripts/build_msgs.py $(MSG_SOURCES)
	mkdir -p build
	$(VPY) scripts/build_msgs.py > build/build_msgs.log 2>&1 || (tail -n 40 build/build_msgs.log; exit 1)
	touch $@

$(VENV)/.packages-stamp: $(VENV)/.deps-stamp $(SETUP_FILES)
	$(VPY) -m pip install --quiet --no-deps --no-build-isolation --config-settings editable_mode=compat $(foreach p,$(PACKAGES),-e ./$(p))
	touch $@

# The compiled (numba) training kernels, plant stepper and PI step, compiled once here into numba's cache
# (about 30 s) by one short HJBPPO and one short PPO training update and a PI, instead of in a user's first run.
# A change to any of these files clears the whole cache first: a cached kernel that calls one of another file
# (the collection step calls plant.step_batch_serial) is not invalidated by numba when only that file changes.
KERNEL_FILES := $(wildcard packcool_trainer/packcool_trainer/*.py) packcool_sim/packcool_sim/plant.py \
	packcool_controller/packcool_controller/classical.py
$(VENV)/.kernels-stamp: $(VENV)/.packages-stamp $(KERNEL_FILES)
	rm -rf build/kernel-warm-up
	find $(PACKAGES) -name '*.nbi' -delete -o -name '*.nbc' -delete   # numba checks only a function's own file
	for algorithm in hjbppo ppo; do \
		$(VPY) -m packcool_trainer.train --algorithm $$algorithm --steps 1024 --no-validation --no-tensorboard \
			--no-critic-process --no-progress --out build/kernel-warm-up/$$algorithm > build/kernel-warm-up.log 2>&1 \
			|| { tail -n 20 build/kernel-warm-up.log; exit 1; }; \
	done
	rm -rf build/kernel-warm-up
	$(VPY) -c "from packcool_controller.classical import PIPolicy; PIPolicy(0.01)"
	touch $@

run: setup
	$(VPY) run_system.py --policy hjbppo

lint: setup
	$(VPY) -m ruff check .

test: lint
	$(VPY) -m pytest tests

# The ROS-free tests alone (numerics, learning, bags, CLIs): pytest markers in tests/conftest.py.
test-core: lint
	$(VPY) -m pytest -m "not ros" tests

bench: setup
	$(VPY) benchmarks/bench_plant.py

# Learner throughput beside Stable-Baselines3 (a benchmark-only extra, installed here only).
bench-train: setup
	$(VPY) -m pip install --quiet "stable-baselines3==2.9.2"
	$(VPY) benchmarks/bench_train.py

clean:
	rm -rf $(VENV) build
