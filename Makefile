# The README's two commands: `make demo` (the main job) and `make test`.
# Both create .venv on first use and install everything from pyproject.toml.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
OUT    ?= out
# rerun sends no usage data from anything started here: it stays silent when
# CI is set, and the install step switches its analytics off for good.
export CI ?= true

.PHONY: demo test quick lint bench docs install browser compose clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev,plots,cluster]'
	-CI=true $(BIN)/rerun analytics disable >/dev/null 2>&1
	touch $(STAMP)

install: $(STAMP)

# The summary is printed once, by launch (dbmc info OUT/demo.mcap would print
# it again from the recording); then the files and how to look at them.
demo: $(STAMP)
	@echo "make demo: the paper's PPT run as a real swarm (500 agents, one host process per core, about a minute on 2 cores)"
	@$(BIN)/dbmc launch --force --run-id demo --out $(OUT)/demo.npz --plot $(OUT)/demo.png \
		--record $(OUT)/demo.mcap --rrd $(OUT)/demo.rrd
	@echo ""
	@echo "files in $(OUT)/: demo.mcap (every message; dbmc info $(OUT)/demo.mcap), demo.rrd (rerun),"
	@echo "                demo.npz (arrays), demo.png (error curves)"
	@if [ -n "$$DISPLAY$$WAYLAND_DISPLAY" ]; then \
		echo "look at them:  $(BIN)/dbmc view $(OUT)/demo.rrd"; \
	else \
		echo "look at them:  $(BIN)/dbmc view $(OUT)/demo.rrd --serve-web   (then open the URL it prints)"; \
	fi

# ruff, then the layout's import contracts ([tool.importlinter] in pyproject.toml).
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports

test: $(STAMP) lint docs browser compose
	$(BIN)/pytest -q

# The fast loop while editing: the pure tests that start no process and take
# no more than a second or two each (markers in pyproject.toml).
quick: $(STAMP)
	$(BIN)/pytest -q -m "not swarm and not slow"

# Headless Chromium for the web-viewer test (tests/test_recorder.py): installed
# with apt-get when it is missing and this runs as root on a Debian-like system;
# elsewhere the test skips and says why. --no-install-recommends keeps it to
# the browser and its libraries (about a minute on CI, once).
browser:
	@command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || \
	if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
		echo "installing chromium for the web-viewer test (apt-get)"; \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium >/dev/null \
		|| { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium >/dev/null; } \
		|| echo "chromium could not be installed: the web-viewer test will skip"; \
	else echo "no chromium and no root apt-get: the web-viewer test will skip"; fi

# Docker's own compose parser for the compose-file test (tests/test_mesh.py):
# Debian's docker-compose (`docker-compose config` reads and validates a file
# with no Docker engine), installed like chromium above when neither it nor
# the `docker compose` plugin is here; elsewhere the test skips and says why.
compose:
	@docker compose version >/dev/null 2>&1 || command -v docker-compose >/dev/null 2>&1 || \
	if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
		echo "installing docker-compose for the compose-file test (apt-get)"; \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends docker-compose >/dev/null \
		|| { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends docker-compose >/dev/null; } \
		|| echo "docker-compose could not be installed: the compose-file test will skip"; \
	else echo "no docker-compose and no root apt-get: the compose-file test will skip"; fi

bench: $(STAMP)
	$(BIN)/python -m bench

# The reference site (docs/, mkdocs.yml) into site/. --strict: a broken link or
# anchor, or a docstring the API page cannot render, fails the build.
DOCS_STAMP := $(VENV)/.docs-installed
$(DOCS_STAMP): $(STAMP)
	$(BIN)/pip install --quiet -e '.[docs]'
	touch $(DOCS_STAMP)

docs: $(DOCS_STAMP)
	$(BIN)/mkdocs build --strict -d site

clean:
	rm -rf $(OUT) site .pytest_cache .ruff_cache
