# The few commands people type. `make replay` sets up .venv on first use.
PY     ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
SPLIT  ?= valid_unseen

LLM    ?= offline
EXTRA  ?=
HP     := $(BIN)/hplan
ARGS   := llm=$(LLM) $(EXTRA)
ABLATIONS := hindsight no_adapter no_hindsight
BASELINES := hindsight llm_planner open_loop oracle
SEEDS  ?=
LIMIT  ?=
TABLE  ?= table3
comma  := ,

.PHONY: setup replay stats test quick bench lint pool collect relabel reproduce smoke table2 table3 table4 table5 robustness evals-of estimate

$(BIN)/hplan: pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $@

setup: $(BIN)/hplan  ## create .venv and install hplan with its test extras

replay: setup  ## the main job for now: expert replay of $(SPLIT) through the symbolic executor
	$(BIN)/hplan replay --split $(SPLIT) --overwrite

pool: setup  ## the few-shot pool (20 train trajectories per task type); reused when it exists
	$(HP) pool $(ARGS)

collect: pool  ## the planner on the pool tasks, leave-one-out; resumes
	$(HP) collect $(ARGS)

relabel: collect  ## the hindsight pool from the collected rollouts; resumes
	$(HP) relabel $(ARGS)

reproduce: relabel  ## the main job: the Hindsight Planner on valid_unseen (offline default: minutes)
	$(HP) eval --split valid_unseen $(ARGS)

smoke: setup  ## the whole pipeline on ~20 episodes per split (CI)
	$(MAKE) relabel EXTRA="experiment=smoke $(EXTRA)"
	for s in valid_seen valid_unseen; do $(HP) eval --split $$s $(ARGS) experiment=smoke || exit 1; done

# eval runs are reused (and resumed) when they exist for the same config
define evals
	for p in $(1); do for s in valid_seen valid_unseen; do \
	  $(HP) eval --split $$s planner=$$p $(ARGS) || exit 1; done; done
endef

table2: relabel  ## SR/GC on both valid splits: hindsight, llm_planner, open_loop, oracle
	$(call evals,$(BASELINES))
	$(HP) tables --table table2 $(ARGS)

# table3 SEEDS=0,1,2: the ablation once per pool draw (pool, collect, relabel and evals per seed, each in its
# own eval folder), then one table pooling the seeds with their mean and spread
table3: relabel  ## the ablation on both valid splits: base, w/o Adapter, w/o hindsight (SEEDS=0,1,2: per pool seed)
ifeq ($(SEEDS),)
	$(call evals,$(ABLATIONS))
	$(HP) tables --table table3 $(ARGS)
else
	for seed in $(subst $(comma), ,$(SEEDS)); do \
	  $(MAKE) relabel EXTRA="pool.seed=$$seed $(EXTRA)" || exit 1; \
	  $(MAKE) --no-print-directory evals-of PLANNERS="$(ABLATIONS)" EXTRA="pool.seed=$$seed $(EXTRA)" || exit 1; done
	$(HP) tables --table table3 --seeds $(SEEDS) $(ARGS)
endif

evals-of:  # the evals of $(PLANNERS) on both valid splits (table3 SEEDS=... runs it once per seed)
	$(call evals,$(PLANNERS))

table4: relabel  ## average sub-goal length per task type, expert and as planned
	$(call evals,$(ABLATIONS))
	$(HP) tables --table table4 $(ARGS)

table5: relabel  ## SR per task type on valid_seen for the three ablation variants
	$(call evals,$(ABLATIONS))
	$(HP) tables --table table5 $(ARGS)

robustness: relabel  ## SR against the executor's failure rate: hindsight, llm_planner, open_loop on $(SPLIT) (LIMIT=N: a quick look)
	$(HP) robustness --split $(SPLIT) $(if $(LIMIT),--limit $(LIMIT)) $(ARGS)

estimate: setup  ## the bill before `make $(TABLE) LLM=...`: calls, tokens, $ (LIMIT=N episodes a split, default 20)
	$(HP) estimate --table $(TABLE) --limit $(or $(LIMIT),20) $(ARGS)

stats: setup  ## the expert's sub-goal lengths per task type (paper Table 4)
	$(BIN)/hplan data stats --split valid_seen

test: setup  ## the whole test suite (what CI runs), over every core
	$(BIN)/python -m pytest -q -n auto --dist worksteal

quick: setup  ## the fast tests only
	$(BIN)/python -m pytest -q -n auto --dist worksteal -m "not slow"

bench: relabel  ## speed and memory targets, printed
	$(BIN)/python benchmarks/bench_replay.py
	$(BIN)/python benchmarks/bench_llm.py
	$(BIN)/python benchmarks/bench_robust.py
	$(BIN)/python benchmarks/bench_adapter.py
	$(BIN)/python benchmarks/bench_intervals.py
	$(BIN)/python benchmarks/bench_beam.py $(ARGS)
	$(BIN)/python benchmarks/bench_report.py $(ARGS)
	$(BIN)/python benchmarks/bench_eval.py --old eff3704

lint: setup
	$(BIN)/ruff check src tests benchmarks
