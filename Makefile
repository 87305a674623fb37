.PHONY: setup demo test lint format bench scene

setup:
	./scripts/setup.sh

demo: setup
	RAY_AUTH_MODE=disabled .venv/bin/indoornav demo

# A fresh checkout gets set up first, so `make test` alone works on a new machine.
.venv/bin/python:
	./scripts/setup.sh

test: .venv/bin/python
	./scripts/test.sh

lint:
	.venv/bin/ruff check .
	.venv/bin/ruff format --check .

format:
	.venv/bin/ruff format .
	.venv/bin/ruff check --fix .

bench:
	RAY_AUTH_MODE=disabled .venv/bin/python -m bench

scene:
	.venv/bin/indoornav scene generate --seed 1 --size small --out data/scenes/small-1
