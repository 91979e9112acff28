# Fresh clone: `make demo` (one simulated inspection run), `make test` (the whole suite).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test venv bench clean pi-install

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/rover drive --sim --distance 20 --out runs/

# two workers, a test file per worker at a time (tests/conftest.py groups them): the suite is
# partly waits on real devices and servers, which overlap; never more workers than the 2 cores
test: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist loadgroup

# the benchmarks are separate commands, each with its figures and command in bench/RESULTS.md
bench: $(STAMP)
	@grep -h '^    \.venv/bin/python -m bench\.' bench/RESULTS.md | sed 's/^ *//' | sort -u

# On the Raspberry Pi (Bookworm): apt packages, /opt/rover venv, units, `rover doctor`
pi-install:
	sudo scripts/pi-install.sh

clean:
	rm -rf $(VENV) runs build *.egg-info
