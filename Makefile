# trfcd: `make demo` and `make test` work from a fresh clone. They create .venv, install what they need
# (torch exactly ==2.13.0, the CPU build on these machines; mosquitto for the MQTT tests) and are idempotent.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.stamp-install

.PHONY: all venv demo test lint format bench evaluate clean deb

all: test

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# Re-install only when the project metadata changes.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet "torch==2.13.0"
	$(BIN)/pip install --quiet -e ".[sim,train,plot,test]"
	touch $(STAMP)

venv: $(STAMP)

# Debian packages the tests use (the MQTT broker); installed only when missing, and only as root.
deb:
	@if ! command -v mosquitto >/dev/null 2>&1 && ! test -x /usr/sbin/mosquitto && [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		echo "installing mosquitto (MQTT tests)"; \
		apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mosquitto >/dev/null; \
	fi

demo: $(STAMP)
	$(BIN)/trfcd demo

test: $(STAMP) deb
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

bench: $(STAMP)
	$(BIN)/trfcd bench

evaluate: $(STAMP)
	$(BIN)/trfcd evaluate

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
