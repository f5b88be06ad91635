# Two commands for a fresh Debian machine with Python 3.11: `make demo`, `make test`.
# Each sets up what it needs (idempotent): Debian packages for Open3D, a .venv, pinned packages.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test setup system-deps clean

system-deps:
	@# Open3D's import needs libusb (and libgomp); install them only when missing.
	@if ! ldconfig -p | grep -q libusb-1.0.so.0 || ! ldconfig -p | grep -q libgomp.so.1; then \
		echo "installing Debian packages for Open3D"; \
		SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
		$$SUDO apt-get install -y libusb-1.0-0 libgomp1 || { $$SUDO apt-get update && $$SUDO apt-get install -y libusb-1.0-0 libgomp1; }; \
	fi

$(STAMP): pyproject.toml
	@$(MAKE) --no-print-directory system-deps
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	@# torch first, pinned to the CPU build that lies on the machine.
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

demo: setup
	$(BIN)/livepose demo

test: setup
	$(BIN)/python -m pytest -n 2 -q

clean:
	rm -rf $(VENV) outputs multirun
