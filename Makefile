PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test install clean bench reproduce

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet "torch==2.13.0"
	$(BIN)/pip install --quiet -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/coff demo --out report

reproduce: $(STAMP)
	$(BIN)/coff reproduce --out report/reproduce

test: $(STAMP)
	$(BIN)/python -m pytest tests

BENCH_DATA := bench_data

bench: $(STAMP)
	$(BIN)/coff simulate --scenario mix --lidar vlp16 --senders 3 --scenarios 3 --frames 3 --split test --seed 7 --out $(BENCH_DATA)
	$(BIN)/python bench/sim.py
	$(BIN)/python bench/detector.py --data $(BENCH_DATA) --split test
	$(BIN)/python bench/fusion.py --weights default
	$(BIN)/python bench/fusion_paths.py --threads 2 --repeats 15
	$(BIN)/python bench/v2v.py --data $(BENCH_DATA) --split test --frames 4
	$(BIN)/python bench/encoding_ap.py --data $(BENCH_DATA) --split test
	$(BIN)/python bench/runtime.py --threads 2 --repeats 15
	$(BIN)/python bench/receiver.py --data $(BENCH_DATA) --split test --threads 2
	$(BIN)/python bench/sender_cells.py --data $(BENCH_DATA) --split test --frames 27 --threads 2
	$(BIN)/python bench/equivariance.py --weights ego --frames 6 --pivot origin
	$(BIN)/python bench/stats.py
	$(BIN)/python bench/formats.py --senders 2

clean:
	rm -rf $(VENV) report build *.egg-info $(BENCH_DATA)
