# The two commands of the README: `make demo` and `make test`. Both set up .venv first.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# Where torch comes from: the pinned CPU build (constraints.txt). Elsewhere, point pip at another
# wheel index for torch, e.g. `make test TORCH_INDEX_URL=<your PyTorch CPU wheel index>`.
TORCH_INDEX_URL ?=
PIP_INDEX := $(if $(TORCH_INDEX_URL),--extra-index-url $(TORCH_INDEX_URL),)
STAMP := $(VENV)/.installed
PYTEST_ARGS ?=
DEMO_OUT ?= results/demo

.PHONY: install test test-fast validate validate-surrogate bench robustness efficiency sensitivities reversal pages pages-quick demo lint format constraints clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

# Reinstalls only when the project's requirements change: a second `make test` starts at once.
$(STAMP): pyproject.toml constraints.txt | $(BIN)/python
	$(BIN)/python -m pip install --quiet --disable-pip-version-check $(PIP_INDEX) -c constraints.txt -e ".[dev,dask]"
	touch $(STAMP)

# Like byte-compiling at install: the solver's kernels compiled once into numba's cache (about
# 30 s on 2 cores; hifi_solver/precompile.py), so that the first solve loads them; again when a
# compiled source changes (a later solve would compile it anyway, with a line on stderr).
COMPILED := $(VENV)/.compiled
$(COMPILED): $(STAMP) $(addprefix hifi_solver/,_kernels.py dynamics/coupled.py _model_codes.py engine/kinematics.py _numba_cache.py)
	$(BIN)/python -m hifi_solver.precompile
	touch $(COMPILED)

install: $(STAMP) $(COMPILED)

test: install
	$(BIN)/python -m pytest $(PYTEST_ARGS)

# The inner loop of a developer: the default tests less the end-to-end workflows (integration).
test-fast: install
	$(BIN)/python -m pytest -m "not slow and not integration" $(PYTEST_ARGS)

validate: install
	$(BIN)/python -m pytest -m slow $(PYTEST_ARGS)

# Each benchmark prints one JSON object. The robustness run (200 cycle simulations, most of an
# hour on 2 cores) and the optimisation runs (the efficiency run's eleven arms, 200 solver runs a
# seed each, and a 300-design warm-start dataset; the two-objective run's three arms: hours) have
# their own targets.
LONG_BENCHMARKS := benchmarks/bench_robustness.py benchmarks/bench_optimize_efficiency.py \
	benchmarks/bench_optimize_pareto.py
bench: install
	@for script in $(filter-out $(LONG_BENCHMARKS),$(wildcard benchmarks/bench_*.py)); do \
		echo "== $$script" >&2; $(BIN)/python $$script || exit 1; done

robustness: install
	$(BIN)/python benchmarks/bench_robustness.py --n 200 --workers 2

# The warm arm's dataset: 300 designs of the full default space (resumable; about 12 minutes on 2 cores).
EFFICIENCY_WARM ?= data/efficiency-warm
# The page's own figures, while there are any: its f* design stays a candidate for the next f*.
EFFICIENCY_PAGE := docs/benchmarks/optimize-efficiency/optimize_efficiency.json
efficiency: install
	$(BIN)/tlocr generate --n 300 --seed 1 --out $(EFFICIENCY_WARM) --workers 2 --no-track
	$(BIN)/python benchmarks/bench_optimize_efficiency.py --budgets 25 50 100 200 --seeds 5 --gp-seeds 5 \
		--workers 2 --arms tpe_independent tpe gp slsqp cobyqa slsqp_sensitivities qlognei scbo loop loop_gradients loop_warm --warm-data $(EFFICIENCY_WARM) \
		--loop-budget 100 --cache results/efficiency --polish 60 --resolve --report docs/benchmarks/optimize-efficiency \
		$(if $(wildcard $(EFFICIENCY_PAGE)),--known $(EFFICIENCY_PAGE))
	$(BIN)/python benchmarks/bench_optimize_pareto.py --budgets 25 50 100 --seeds 3 --workers 2 \
		--cache results/pareto --report docs/benchmarks/optimize-pareto

# The surrogate's must-show figures (issues 8 and 32): builds (or resumes) a 10 000-design dataset
# of the default space (~40 min on 2 cores), 600 designs with the solver's sensitivities (~15 min),
# 50 ring-only designs at the default operating point, and 20 designs twice (default and tenfold
# tighter solver tolerances: the noise floor); trains with HPO and the full evaluation; measures
# the queries, gradient-enhanced against plain training, and writes docs/benchmarks/surrogate.
VALIDATION_DATA ?= data
VALIDATION_OUT ?= results/validate-surrogate
SURROGATE_PAGE ?= docs/benchmarks/surrogate
TIGHT := --set numerics.newton_tolerance=1e-7 --set numerics.step_tolerance=5e-3 --set numerics.periodicity_tolerance=1e-4
validate-surrogate: install
	$(BIN)/tlocr generate --n 10000 --seed 0 --out $(VALIDATION_DATA)/default-10000
	$(BIN)/tlocr generate --n 600 --seed 5 --out $(VALIDATION_DATA)/sensitivities-600 --sensitivities
	$(BIN)/tlocr generate --space validation/ring_only_space.toml --n 50 --seed 1 --out $(VALIDATION_DATA)/ring-only-50
	$(BIN)/tlocr generate --n 20 --seed 2 --out $(VALIDATION_DATA)/noise-20
	$(BIN)/tlocr generate --n 20 --seed 2 --out $(VALIDATION_DATA)/noise-20-tight $(TIGHT)
	$(BIN)/tlocr train --data $(VALIDATION_DATA)/default-10000 --full-evaluation --out $(VALIDATION_OUT)
	$(BIN)/python benchmarks/bench_surrogate.py --model $(VALIDATION_OUT)/surrogate > $(VALIDATION_OUT)/query.json
	$(BIN)/python validation/gradient_training.py --plain $(VALIDATION_DATA)/default-10000 \
		--sensitive $(VALIDATION_DATA)/sensitivities-600 --report $(SURROGATE_PAGE)
	$(BIN)/python validation/calibration_seeds.py --data $(VALIDATION_DATA)/default-10000 --train $(VALIDATION_OUT) \
		--json $(VALIDATION_OUT)/calibration_seeds.json
# The verdicts (exit 1 on a missed target) come last: issue 8's table, then issue 32's page.
	$(BIN)/python validation/validate_surrogate.py --train $(VALIDATION_OUT) --ranking $(VALIDATION_DATA)/ring-only-50 \
		--noise $(VALIDATION_DATA)/noise-20 $(VALIDATION_DATA)/noise-20-tight; \
	issue8=$$?; $(BIN)/python validation/surrogate_report.py --train $(VALIDATION_OUT) \
		--gradients $(SURROGATE_PAGE)/gradient_training.json --query $(VALIDATION_OUT)/query.json \
		--report $(SURROGATE_PAGE) && exit $$issue8

# The sensitivities' cost (issue 30) and their step study against central differences (13 designs).
SENSITIVITIES_PAGE := docs/benchmarks/sensitivities
sensitivities: install
	$(BIN)/python benchmarks/bench_sensitivities.py --out $(SENSITIVITIES_PAGE)/bench_sensitivities.json
	$(BIN)/python validation/sensitivity_study.py --out $(SENSITIVITIES_PAGE)

# The paper's reversal study (docs/model.md 6.6): its checks, tables and plot (42 cycle runs, under a minute).
reversal: install
	$(BIN)/python validation/reversal_bump.py --out docs/benchmarks/reversal-bump

# docs/benchmarks/, each page written by what measured it (benchmarks/pages.py), stamped with the
# solver version and commit: `pages-quick` the quick benchmarks one after another and the default
# suite's measured figures (most of an hour on 2 cores, idle); `pages` all of them (hours).
pages-quick: install
	$(BIN)/python benchmarks/pages.py quick
	$(BIN)/python -m pytest --figures-page docs/benchmarks/tests $(PYTEST_ARGS)
	$(BIN)/python benchmarks/pages.py index

pages: pages-quick sensitivities reversal efficiency validate-surrogate
	$(BIN)/python benchmarks/pages.py index

# The main job (pipelines/demo.py): 120 solver designs, the surrogate, a verified 2-round optimisation.
demo: install
	$(BIN)/python -m pipelines.demo --out $(DEMO_OUT)

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: install
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

# Re-pin every dependency from a working environment (after changing pyproject.toml).
constraints: install
	{ head -n 3 constraints.txt; $(BIN)/python -m pip freeze --exclude-editable | sed 's/+cpu//'; } > constraints.txt.new
	mv constraints.txt.new constraints.txt

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
