# The two commands of README.md.  Both create and use .venv/ (scripts/setup.sh).
.PHONY: demo test setup
setup:
	@bash scripts/setup.sh
demo: setup
	@bash scripts/demo.sh
test: setup
	@bash scripts/test.sh
