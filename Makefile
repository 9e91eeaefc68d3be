# Two targets do all the set-up on a fresh machine, idempotently: `make demo` and `make test`.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# glibc maps and unmaps every >32 MB activation on each op without these (the official code's
# Panda update, measured here: 12.8 s without, 7.8 s with them; BENCHMARKS.md, learner section).
export MALLOC_MMAP_MAX_ := 0
export MALLOC_TRIM_THRESHOLD_ := 100000000000
# Python's bytecode cache on, whatever the shell says: with PYTHONDONTWRITEBYTECODE set (as in
# some containers) every process a test starts compiles this project's modules again (the
# roles' imports: 2.26 -> 2.16 s of CPU, median of 8 runs here; ~150 processes per `make test`).
unexport PYTHONDONTWRITEBYTECODE

.PHONY: demo test test-quick test-slow install check-render lint

$(BIN)/python:
	$(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)

# torch first and pinned to the local CPU build: any other spec pulls a multi-GB CUDA build.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev,analysis,tracking]'
	touch $(STAMP)

install: $(STAMP) check-render

# MuJoCo renders headless through EGL (Mesa llvmpipe on a CPU machine).
check-render: $(STAMP)
	@MUJOCO_GL=$${MUJOCO_GL:-egl} $(BIN)/python -c "import mujoco; c = mujoco.GLContext(16, 16); c.make_current(); c.free()" 2>/dev/null \
	  || { echo "headless rendering failed: install Mesa EGL with 'apt-get install -y libegl1 libegl-mesa0 libgl1-mesa-dri' (or set MUJOCO_GL=osmesa after 'apt-get install -y libosmesa6')"; exit 1; }

# Part 1 learns (the smoke task: the claim in miniature, as tests/test_learning.py); part 2 shows
# the system on Panda Reach, which takes hours to learn here (README, Results).
demo: install
	@echo "== demo 0/2 (about 1 min): two shipped policies, evaluated offline, each with a video"
	@echo "   a) demo/smoke-mvd (about 15 s): MVD trained on both cameras of the smoke task (6,000 env steps), on"
	@echo "      both cameras and on each alone, zero-shot (1.00 on each when exported), then one episode"
	@echo "      (runs/demo-episode.mp4) in which cam_b fails at step 5: cam_a alone from then on"
	@mkdir -p runs
	$(BIN)/mvd-cluster evaluate --checkpoint demo/smoke-mvd --cameras all --cameras each --episodes 20 --csv runs/demo-eval.csv
	$(BIN)/mvd-cluster video demo/smoke-mvd --fail cam_b@5 --out runs/demo-episode.mp4
	@echo "   b) demo/panda-reach-first_person (about 50 s): Panda Reach learned from its first-person camera"
	@echo "      at 32 px on this kind of CPU (the learning study's single-camera run, 57,500 env steps;"
	@echo "      0.93 final-step success on 40 new goals when exported), 20 episodes, then one (runs/demo-panda-reach.mp4:"
	@echo "      its camera beside a third-person one that the policy never sees)"
	$(BIN)/mvd-cluster evaluate --checkpoint demo/panda-reach-first_person --episodes 20 --csv runs/demo-panda-eval.csv
	$(BIN)/mvd-cluster video demo/panda-reach-first_person --onlooker third_person_front --out runs/demo-panda-reach.mp4
	@echo "== demo 1/2 (about 2 min on 2 CPU cores): MVD learns the smoke task from two 16-px cameras,"
	@echo "   evaluated every 500 steps on both cameras and on each alone (0.6-1.0 success on each by the end)"
	$(BIN)/mvd-cluster up --actors 2 --preset smoke-learn --evaluators all,each
	@echo "== demo 2/2 (about 8 min): the same system on Panda Reach (3 cameras, 84 px): a short run at"
	@echo "   a tenth of an update per env step that shows the roles and the live table, not learning"
	$(BIN)/mvd-cluster up --actors 2 --preset panda-reach --steps 1500 --init-steps 1000 --utd 0.1 --eval-every 500 --eval-episodes 3 --set agent.batch_size=32

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy protocol/ mvd/ learner/ actors/ deploy/ experiments/ runtime/ benchmarks/ tests/

# Two workers; each test module runs whole on one of them, in file order, and the cluster
# modules are two groups, one per worker (tests/conftest.py).
test: install lint
	$(BIN)/pytest -q -m "not slow" -n 2 --dist loadgroup

# The edit loop: the same but for the system tests (tests/conftest.py SYSTEM); CI runs `test`.
test-quick: install lint
	$(BIN)/pytest -q -m "not slow and not system" -n 2 --dist loadgroup

test-slow: install
	$(BIN)/pytest -q -m slow
