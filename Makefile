# Workbench entry points. Everything runs inside .venv, created on demand from the pinned lists.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
CROSSING ?= demo
CORES  ?= 2
# pytest processes of make test (pytest-xdist; each test file stays in one process, so a
# module's fixture is built once)
TEST_JOBS ?= $(CORES)

.PHONY: venv test demo verify bench clean-demo lab

$(VENV)/.installed: environment.txt environment-nodeps.txt pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade --quiet pip==25.2 setuptools==80.9.0 wheel
	$(PY) -m pip install --quiet -r environment.txt
	$(PY) -m pip install --quiet --no-deps -r environment-nodeps.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	$(PY) -m ipykernel install --sys-prefix --name python3 >/dev/null
	touch $@

venv: $(VENV)/.installed

test: venv
	$(PY) -m pytest -q -n $(TEST_JOBS) --dist loadfile

demo: venv
	@$(PY) -m lib.crossing check $(CROSSING)
	$(VENV)/bin/snakemake --cores $(CORES) --rerun-incomplete --config crossings=$(CROSSING)
	$(PY) -m lib.report_summary $(CROSSING)

verify: venv
	$(PY) -m lib.evidence verify $(CROSSING)

bench: venv
	$(PY) -m lib.bench

lab: venv
	$(VENV)/bin/jupyter lab notebooks/

clean-demo:
	rm -rf data/raw/demo data/interim/demo data/processed/demo
