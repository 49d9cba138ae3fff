# Convenience targets; the README's commands are the canonical ones.
.PHONY: setup format lint type test test-slow demo bench

setup:
	python3 -m venv .venv && .venv/bin/pip install -e '.[dev,slurm,video,wandb]'

format:
	.venv/bin/ruff format src tests benchmarks experiments
	.venv/bin/ruff check --fix src tests benchmarks experiments

lint:
	.venv/bin/ruff check src tests benchmarks experiments
	.venv/bin/ruff format --check src tests benchmarks experiments

type:
	.venv/bin/mypy src/selfref

test:
	.venv/bin/pytest

test-slow:
	.venv/bin/pytest -m slow

demo:
	.venv/bin/selfref demo

bench:
	.venv/bin/python benchmarks/train_speed.py
