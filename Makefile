# great-infer: build, test, goldens, benchmarks. `make help` lists the targets.
# Targets that regenerate goldens or run torch need a Python with torch (tools/README.md);
# the tests and CI never do.
PYTHON ?= /opt/torchenv/bin/python
CARGO  ?= cargo
PAIR   := testdata/official/e2e/left.png testdata/official/e2e/right.png

.PHONY: help build demo test lint golden check-official bench bench-kernels test-tools ci fuzz pth-fixtures check-pth

help:
	@echo "build          release binary target/release/great-infer"
	@echo "demo           run great-infer on the bundled pair (synth-v1 weights) -> disp.pfm, disp_preview.png"
	@echo "test           the whole test suite (no torch needed)"
	@echo "lint           rustfmt --check and clippy -D warnings"
	@echo "golden         regenerate every golden under testdata/ from torch (needs PYTHON with torch)"
	@echo "check-official our torch reference (the GREAT networks and the baselines) against the authors' golden outputs"
	@echo "bench          great-infer vs the torch reference (and ONNX Runtime / OpenVINO f32 and bf16 / --precision bf16 where installed and the CPU has them), 384x1248, default iterations, 2 threads; then peak memory vs size (0.5, 1.5, 5.9 MP) under both memory plans"
	@echo "bench-kernels  conv / GEMM GFLOP/s of ours and torch on GREAT-IGEV's real shapes"
	@echo "test-tools     tests of the Python tools (needs torch)"
	@echo "fuzz           long fuzz run of every file reader, FUZZ_SECONDS per target (default 600); figures in docs/fuzzing.md"
	@echo "pth-fixtures   regenerate testdata/pth (needs PYTHON with torch)"
	@echo "check-pth      full-size .pth checkpoints saved by torch give byte-identical output (needs torch)"

build:
	$(CARGO) build --release -p great-infer

demo: build
	./target/release/great-infer --weights synth:0 --timings $(PAIR) -o disp.pfm --preview disp_preview.png

test:
	$(CARGO) test --release --workspace

lint:
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --workspace --all-targets -- -D warnings

golden:
	$(PYTHON) tools/goldens/tensor_ops.py
	$(PYTHON) tools/goldens/kernels.py
	$(PYTHON) tools/goldens/blocks.py
	$(PYTHON) tools/goldens/blocks_raft_selective.py
	$(PYTHON) tools/gen_synth_vectors.py
	$(PYTHON) tools/gen_model_goldens.py
	$(PYTHON) tools/gen_model_goldens.py --model great_raft
	$(PYTHON) tools/gen_model_goldens.py --model great_selective
	$(PYTHON) tools/gen_model_goldens.py --model raft_stereo
	$(PYTHON) tools/gen_model_goldens.py --model raft_stereo_realtime
	$(PYTHON) tools/gen_model_goldens.py --model raft_stereo_rvc
	$(PYTHON) tools/gen_model_goldens.py --model igev_stereo
	$(PYTHON) tools/gen_model_goldens.py --model selective_igev
	$(PYTHON) tools/gen_intermediate_tolerances.py

check-official:
	$(PYTHON) tools/check_official.py

# BENCH_ARGS go to tools/bench_compare.py, e.g. BENCH_ARGS="--models great-raft --repeat 5 --no-scaling".
BENCH_ARGS ?=
bench: build
	$(PYTHON) tools/bench_compare.py $(BENCH_ARGS)
	$(PYTHON) tools/bench_memory.py $(BENCH_MEMORY_ARGS)

bench-kernels:
	$(CARGO) run --release -p great-kernels --example bench_kernels
	$(PYTHON) tools/bench_kernels_torch.py

test-tools:
	$(PYTHON) tools/test_export_checkpoint.py

FUZZ_SECONDS ?= 600
fuzz:
	$(CARGO) run --profile fuzz -p great-fuzz -- --seconds $(FUZZ_SECONDS)

pth-fixtures:
	$(PYTHON) tools/gen_pth_fixtures.py

check-pth: build
	$(PYTHON) tools/check_pth_e2e.py

ci: lint test
